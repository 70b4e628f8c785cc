"""Splitting datagrams into frames and garbage; header peek; CRC status; join; build."""

from __future__ import annotations

import importlib
import random
from collections import Counter

import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect

from mavguard.protocol import (
    CRC_EXTRA,
    CrcStatus,
    Frame,
    Garbage,
    GarbageReason,
    LocalProtocolError,
    RemoteProtocolError,
    build_frame,
    crc_extra_table,
    frames,
    join,
    parse_frame,
    split,
    truncate_payload,
)

from .support import KEY, fabricate_v2, marker_free_garbage, pack, parse_one, random_message

# the module (the package's ``frames`` is the function of that name)
frames_module = importlib.import_module("mavguard.protocol.frames")


def _random_frame(rng: random.Random) -> bytes:
    """A pymavlink-encoded frame: random msgid, v1 or v2, signed or not."""
    msg = random_message(rng)
    version = 1 if msg.get_msgId() < 256 and rng.random() < 0.3 else 2
    signed = version == 2 and rng.random() < 0.3
    return pack(
        msg, version=version, sysid=rng.randint(0, 255), compid=rng.randint(0, 255),
        seq=rng.randint(0, 255), key=KEY if signed else None,
        link_id=rng.randint(0, 255), timestamp=rng.randint(0, 1 << 47),
    )


def _unknown_frame(rng: random.Random) -> bytes:
    payload = bytes(rng.randint(0, 255) for _ in range(rng.randint(1, 40)))
    return fabricate_v2(60000, payload, crc=rng.randint(0, 0xFFFF), seq=rng.randint(0, 255))


def _assert_covers(items, data: bytes) -> None:
    """Items are contiguous, in order, and cover every byte exactly once."""
    pos = 0
    for item in items:
        assert item.offset == pos and item.length > 0
        pos = item.end
    assert pos == len(data)
    assert join(items) == data
    for a, b in zip(items, items[1:]):  # garbage runs are merged
        assert not (type(a) is Garbage and type(b) is Garbage)


@pytest.mark.parametrize("seed", range(20))
def test_random_frames_and_garbage_split_exactly(seed):
    rng = random.Random(seed)
    parts, expected = [], []
    for _ in range(rng.randint(1, 12)):
        parts.append(marker_free_garbage(rng))
        frame = _unknown_frame(rng) if rng.random() < 0.1 else _random_frame(rng)
        parts.append(frame)
        expected.append(frame)
    parts.append(marker_free_garbage(rng))
    data = b"".join(parts)

    items = split(data)
    _assert_covers(items, data)
    found = [item for item in items if type(item) is Frame]
    assert [f.raw for f in found] == expected
    for f in found:
        assert f.crc_status is (CrcStatus.UNKNOWN if f.msgid == 60000 else CrcStatus.OK)
    garbage = b"".join(item.raw for item in items if type(item) is Garbage)
    assert garbage == b"".join(parts[0::2])


@pytest.mark.parametrize("seed", range(20))
def test_markers_in_garbage_never_swallow_verified_frames(seed):
    """Garbage full of 0xFD/0xFE bytes: every CRC-verified frame is still found."""
    rng = random.Random(1000 + seed)
    parts, expected = [], []
    for _ in range(rng.randint(1, 10)):
        junk = bytearray(rng.randint(0, 255) for _ in range(rng.randint(0, 30)))
        for _ in range(rng.randint(1, 3)):
            junk.insert(rng.randint(0, len(junk)), rng.choice((0xFD, 0xFE)))
        parts.append(bytes(junk))
        frame = _random_frame(rng)
        parts.append(frame)
        expected.append(frame)
    data = b"".join(parts)

    items = split(data)
    _assert_covers(items, data)
    verified = [item.raw for item in items if type(item) is Frame and item.crc_status is CrcStatus.OK]
    assert verified == expected
    # anything else accepted as a frame is one whose CRC could not be checked
    assert all(item.crc_status is CrcStatus.UNKNOWN for item in items
               if type(item) is Frame and item.raw not in expected)


def test_header_fields_match_pymavlink():
    rng = random.Random(5)
    for _ in range(300):
        raw = _random_frame(rng)
        frame = parse_frame(raw)
        ref = parse_one(raw)
        head = ref.get_header()
        assert frame.version == (2 if raw[0] == 0xFD else 1)
        assert (frame.msgid, frame.seq, frame.sysid, frame.compid) == (
            head.msgId, head.seq, head.srcSystem, head.srcComponent)
        assert frame.payload_len == head.mlen
        assert (frame.incompat_flags, frame.compat_flags) == (head.incompat_flags, head.compat_flags)
        assert frame.signed == bool(head.incompat_flags & 1)
        assert frame.crc == ref.get_crc()
        assert frame.crc_ok() is True
        assert frame.raw == raw and frame.offset == 0 and frame.length == len(raw)
        if frame.signed:
            assert frame.link_id == raw[-13]
            assert frame.timestamp == int.from_bytes(raw[-12:-6], "little")
            assert frame.signature_block == raw[-13:]
        else:
            assert frame.link_id is None and frame.timestamp is None


def test_zero_truncated_payload_is_a_frame():
    hb = dialect.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 0)
    raw = pack(hb)
    frame = parse_frame(raw)
    assert frame.payload_len == 1 and frame.payload == b"\x00"
    assert frame.crc_ok() is True


def test_fd_in_garbage_followed_by_valid_frame():
    valid = pack(dialect.MAVLink_attitude_message(123, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6), seq=4)
    # 0xFD, then a "length" of 0x40: the candidate would cover the valid frame's start
    for junk in (
        b"\x01\xfd\x40\x00",  # candidate msgid read from the valid frame's bytes
        b"\xfd\x40\x00\x00\x00\x01\x01\x60\xea\x00",  # unknown msgid 60000
        b"\xfd\x02\x00\x00\x00\x01\x01\x1e\x00\x00\x00\x00\x00\x00",  # ATTITUDE, bad CRC
        b"\xfe\xff",  # v1 candidate running past the end
    ):
        data = junk + valid + b"\x00"
        items = split(data)
        _assert_covers(items, data)
        assert [type(i) for i in items] == [Garbage, Frame, Garbage], (junk, items)
        assert items[1].raw == valid
        assert items[0].raw == junk


def test_bad_crc_known_msgid_is_garbage():
    raw = bytearray(pack(dialect.MAVLink_local_position_ned_message(1, 2, 3, 4, 5, 6, 7)))
    raw[-1] ^= 0x55
    items = split(bytes(raw))
    assert len(items) == 1 and type(items[0]) is Garbage
    assert items[0].reason is GarbageReason.BAD_CRC
    with pytest.raises(RemoteProtocolError):
        parse_frame(bytes(raw))


def test_unknown_incompat_flag_is_garbage():
    raw = fabricate_v2(0, b"\x00" * 9, incompat=0x02, crc_extra=CRC_EXTRA[0])
    items = split(raw)
    assert len(items) == 1 and items[0].reason is GarbageReason.BAD_FLAGS


@pytest.mark.parametrize("cut", [1, 3, 11, 20])
def test_truncated_frame_at_end_is_garbage(cut):
    first = pack(dialect.MAVLink_heartbeat_message(3, 2, 12, 81, 4, 3), seq=1)
    second = pack(dialect.MAVLink_local_position_ned_message(9, 1, 2, 3, 4, 5, 6), seq=2)
    data = first + second[:-cut]
    items = split(data)
    _assert_covers(items, data)
    assert type(items[0]) is Frame and items[0].raw == first
    assert len(items) == 2 and type(items[1]) is Garbage
    assert items[1].reason is GarbageReason.TRUNCATED


def test_crc_extra_is_common_and_ardupilotmega():
    """The default table is read from ardupilotmega alone (it includes common): the same
    table as both dialects read together."""
    assert dict(CRC_EXTRA) == dict(crc_extra_table(("common", "ardupilotmega")))


def test_unknown_msgid_passes_with_unknown_crc():
    raw = fabricate_v2(60000, b"\x01\x02\x03\xfd\x04", crc=0x1234)
    assert 60000 not in CRC_EXTRA
    data = raw + pack(dialect.MAVLink_heartbeat_message(0, 2, 3, 4, 5, 3))
    items = split(data)
    assert [type(i) for i in items] == [Frame, Frame]
    frame = items[0]
    assert frame.raw == raw and frame.msgid == 60000
    assert frame.crc_status is CrcStatus.UNKNOWN and frame.crc_ok() is None
    assert frame.crc == 0x1234 and frame.payload == b"\x01\x02\x03\xfd\x04"
    # with the right CRC_EXTRA the caller can still check it
    good = fabricate_v2(60000, b"\x05", crc_extra=77)
    assert parse_frame(good).check_crc(77) and not parse_frame(good).check_crc(78)


def test_unknown_candidate_spanning_a_verified_frame_yields_to_it():
    valid = pack(dialect.MAVLink_heartbeat_message(0, 2, 3, 4, 5, 3), seq=9)
    unknown_header = b"\xfd\x30\x00\x00\x00\x01\x01\x60\xea\x00"
    data = unknown_header + valid + bytes(0x30 + 2 - len(valid))
    items = split(data)
    _assert_covers(items, data)
    assert items[0].reason is GarbageReason.OVERLAP
    assert [i.raw for i in items if type(i) is Frame] == [valid]


def test_custom_crc_table():
    raw = pack(dialect.MAVLink_heartbeat_message(0, 2, 3, 4, 5, 3))
    (frame,) = frames(raw, crc_extra={})
    assert frame.crc_status is CrcStatus.UNKNOWN
    assert frames(raw, crc_extra={0: 51}) == []  # wrong CRC_EXTRA -> not a frame
    items = split(raw, crc_extra={0: 51})
    assert type(items[0]) is Garbage and items[0].reason is GarbageReason.BAD_CRC


def test_adversarial_markers_cost_linear_time(monkeypatch):
    """64 KiB of markers and unknown-msgid headers, with verified frames inside, must not
    go quadratic.

    Counted, not timed (a wall-clock bound is flaky on a loaded machine; bench/protocol.py
    prints the time): the work of ``split`` is its examinations of candidates (``_probe``,
    each bounded by one frame's length), and each position is examined at most twice,
    once by the split itself and once by the look for a verified frame inside an
    unknown one (``_Verified``).  A look that went over a window again would exceed that
    at once.
    """
    calls = []
    real = frames_module._probe
    monkeypatch.setattr(frames_module, "_probe", lambda data, pos, n, table: calls.append(pos) or
                        real(data, pos, n, table))
    verified = pack(dialect.MAVLink_heartbeat_message(0, 2, 3, 4, 5, 3))
    rng = random.Random(3)
    probes = {}
    for n in (8000, 64000):
        data = bytearray()
        while len(data) < n:
            if rng.random() < 0.01:
                data += verified
            else:
                data.append(rng.choice((0xFD, 0xFD, 0x30, 0x00, 0x60, 0xEA)))
        data = bytes(data)
        calls.clear()
        items = split(data)
        _assert_covers(items, data)
        assert any(getattr(i, "reason", None) is GarbageReason.OVERLAP for i in items)  # the look is made
        assert len(calls) > n // 4  # a third of the input is start markers
        assert max(Counter(calls).values()) <= 2
        probes[n] = len(calls)
    assert probes[64000] / probes[8000] < 8 * 1.25


def test_join_substitutes_by_identity():
    a = pack(dialect.MAVLink_heartbeat_message(0, 2, 3, 4, 5, 3), seq=1)
    b = pack(dialect.MAVLink_heartbeat_message(0, 2, 3, 4, 5, 3), seq=2)
    data = b"\x00" + a + b + b"\x01"
    items = split(data)
    assert join(items, {items[2]: b"XY"}) == b"\x00" + a + b"XY" + b"\x01"
    assert join(items, {items[2]: b""}) == b"\x00" + a + b"\x01"
    assert join(items, {}) == data


def test_input_types_are_accepted():
    raw = pack(dialect.MAVLink_heartbeat_message(0, 2, 3, 4, 5, 3))
    for data in (bytearray(raw), memoryview(raw)):
        (frame,) = split(data)
        assert frame.raw == raw and type(frame.raw) is bytes
    assert split(b"") == []


def test_build_frame_matches_pymavlink():
    rng = random.Random(11)
    for _ in range(200):
        msg = random_message(rng)
        payload = msg.unpacker.pack(*_payload_values(msg))
        for version in (1, 2) if msg.get_msgId() < 256 else (2,):
            ref = pack(msg, version=version, sysid=5, compid=6, seq=7)
            ours = build_frame(msg.get_msgId(), payload, sysid=5, compid=6, seq=7, version=version)
            assert ours == ref


def _payload_values(msg):
    """Full-length payload of a pymavlink message, recovered from its own pack."""
    raw = pack(msg)
    body = raw[10:-2]
    return msg.unpacker.unpack(body + bytes(msg.unpacker.size - len(body)))


def test_truncate_payload_rule():
    assert truncate_payload(b"\x00\x00\x00") == b"\x00"
    assert truncate_payload(b"\x01\x00\x02\x00\x00") == b"\x01\x00\x02"
    assert truncate_payload(b"\x01") == b"\x01"


def test_build_frame_refuses_misuse():
    with pytest.raises(LocalProtocolError):
        build_frame(300, b"\x00", sysid=1, compid=1, seq=0, version=1)
    with pytest.raises(LocalProtocolError):
        build_frame(0, b"\x00" * 9, sysid=1, compid=1, seq=0, incompat_flags=1)
    with pytest.raises(LocalProtocolError):
        build_frame(60000, b"\x00", sysid=1, compid=1, seq=0)
    with pytest.raises(LocalProtocolError):
        build_frame(0, b"\x00" * 9, sysid=256, compid=1, seq=0)
    with pytest.raises(LocalProtocolError):
        build_frame(0, b"\x00" * 9, sysid=1, compid=1, seq=0, version=3)
