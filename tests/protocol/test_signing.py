"""MAVLink 2 signing: interoperability with pymavlink both ways, replay and window rules."""

from __future__ import annotations

import random

import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect

from mavguard.protocol import (
    ONE_MINUTE,
    LocalProtocolError,
    Signer,
    Verdict,
    Verifier,
    mavlink_timestamp,
    parse_frame,
    sign_frame,
    signature_valid,
)
from mavguard.protocol.signing import MAVLINK_EPOCH_UNIX, TICKS_PER_SECOND

from .support import KEY, OTHER_KEY, pack, random_message, receiver

NOW = 3_000_000_000_000  # ~ 2024 in 10 us ticks since 2015


class FakeClock:
    def __init__(self, now: int = NOW):
        self.now = now

    def __call__(self) -> int:
        return self.now


def _hb(seq=0, sysid=1, compid=1, **kw):
    return pack(dialect.MAVLink_heartbeat_message(0, 2, 3, 4, 5, 3), seq=seq, sysid=sysid, compid=compid, **kw)


def test_timestamp_epoch_and_units():
    assert mavlink_timestamp(MAVLINK_EPOCH_UNIX) == 0
    assert mavlink_timestamp(MAVLINK_EPOCH_UNIX + 1.5) == 150_000
    assert TICKS_PER_SECOND == 100_000 and ONE_MINUTE == 6_000_000
    assert mavlink_timestamp(MAVLINK_EPOCH_UNIX - 10) == 0


def test_frames_signed_by_pymavlink_verify_here():
    rng = random.Random(1)
    verifier = Verifier(KEY, clock=FakeClock())
    for i in range(100):
        msg = random_message(rng)
        ts = NOW + i
        raw = pack(msg, key=KEY, link_id=rng.randint(0, 255), timestamp=ts, sysid=1, compid=1, seq=i % 256)
        frame = parse_frame(raw)
        assert frame.signed and frame.timestamp == ts
        assert signature_valid(raw, KEY) and not signature_valid(raw, OTHER_KEY)
        assert verifier.verify(frame) is Verdict.OK


def test_frames_signed_here_are_accepted_by_pymavlink():
    rng = random.Random(2)
    signer = Signer(KEY, link_id=7, clock=FakeClock())
    parser = receiver(KEY, timestamp=NOW)
    for i in range(100):
        msg = random_message(rng)
        unsigned = pack(msg, seq=i % 256, sysid=42, compid=191)
        signed = signer.sign(unsigned)
        m = parser.parse_char(signed)  # raises MAVError on a bad signature or CRC
        assert m is not None and m.get_signed() and m.get_link_id() == 7
        assert m.get_msgId() == msg.get_msgId() and m.get_seq() == i % 256
        assert parse_frame(signed).timestamp == NOW + i
    assert parser.signing.goodsig_count == 100 and parser.signing.badsig_count == 0


def test_signing_unsigned_frame_sets_flag_and_crc():
    raw = _hb()
    signed = sign_frame(raw, KEY, 1, NOW)
    frame = parse_frame(signed)
    assert frame.incompat_flags == 1 and frame.crc_ok() is True and len(signed) == len(raw) + 13
    # re-signing a signed frame replaces only the trailer
    again = sign_frame(signed, KEY, 2, NOW + 5)
    assert again[:-13] == signed[:-13] and parse_frame(again).link_id == 2
    assert signature_valid(again, KEY)


def test_signing_refuses_misuse():
    with pytest.raises(LocalProtocolError):
        sign_frame(_hb(version=1), KEY, 0, NOW)  # MAVLink 1 cannot be signed
    with pytest.raises(LocalProtocolError):
        sign_frame(_hb(), b"short", 0, NOW)
    with pytest.raises(LocalProtocolError):
        sign_frame(_hb(), KEY, 256, NOW)
    with pytest.raises(LocalProtocolError):
        sign_frame(_hb(), KEY, 0, 1 << 48)
    corrupted = bytearray(_hb())
    corrupted[-1] ^= 1
    with pytest.raises(LocalProtocolError):
        sign_frame(bytes(corrupted), KEY, 0, NOW)


def test_signer_never_goes_backwards():
    clock = FakeClock(NOW)
    signer = Signer(KEY, 0, clock=clock, initial_timestamp=NOW + 100)
    stamps = [signer.next_timestamp()]
    clock.now = NOW - 1000  # wall clock stepped back
    stamps += [signer.next_timestamp() for _ in range(3)]
    clock.now = NOW + 10_000
    stamps.append(signer.next_timestamp())
    assert stamps == [NOW + 101, NOW + 102, NOW + 103, NOW + 104, NOW + 10_000]
    assert signer.timestamp == NOW + 10_000


def test_replay_rejected_per_stream():
    verifier = Verifier(KEY, clock=FakeClock())
    a1 = _hb(key=KEY, link_id=0, timestamp=NOW + 10)
    a0 = _hb(key=KEY, link_id=0, timestamp=NOW + 5)
    assert verifier.verify(a1) is Verdict.OK
    assert verifier.verify(a1) is Verdict.REPLAY  # same frame again
    assert verifier.verify(a0) is Verdict.REPLAY  # older timestamp
    # other link, other sysid, other compid: separate streams
    assert verifier.verify(_hb(key=KEY, link_id=1, timestamp=NOW + 5)) is Verdict.OK
    assert verifier.verify(_hb(sysid=2, key=KEY, link_id=0, timestamp=NOW + 5)) is Verdict.OK
    assert verifier.verify(_hb(compid=2, key=KEY, link_id=0, timestamp=NOW + 5)) is Verdict.OK
    assert verifier.verify(_hb(key=KEY, link_id=0, timestamp=NOW + 11)) is Verdict.OK


def test_new_stream_window_is_one_minute():
    clock = FakeClock()
    verifier = Verifier(KEY, clock=clock)
    assert verifier.verify(_hb(key=KEY, timestamp=NOW - ONE_MINUTE - 1)) is Verdict.TOO_OLD
    assert verifier.verify(_hb(key=KEY, timestamp=NOW - ONE_MINUTE)) is Verdict.OK
    # an established stream is only held to monotonicity (MAVLink default) ...
    clock.now = NOW + 10 * ONE_MINUTE
    assert verifier.verify(_hb(key=KEY, timestamp=NOW - ONE_MINUTE + 1)) is Verdict.OK
    # ... unless strict_window: then a frame held back by the link is refused
    strict = Verifier(KEY, clock=clock, strict_window=True)
    assert strict.verify(_hb(key=KEY, timestamp=clock.now)) is Verdict.OK
    clock.now += 2 * ONE_MINUTE
    assert strict.verify(_hb(key=KEY, timestamp=clock.now - 2 * ONE_MINUTE + 1)) is Verdict.TOO_OLD


def test_local_timestamp_follows_accepted_frames():
    verifier = Verifier(KEY, clock=FakeClock(0))  # no real-time clock
    assert verifier.verify(_hb(key=KEY, timestamp=NOW)) is Verdict.OK
    assert verifier.local_timestamp == NOW
    assert verifier.verify(_hb(sysid=9, key=KEY, timestamp=NOW - ONE_MINUTE - 1)) is Verdict.TOO_OLD


def test_max_lead():
    verifier = Verifier(KEY, clock=FakeClock(), max_lead=ONE_MINUTE)
    assert verifier.verify(_hb(key=KEY, timestamp=NOW + ONE_MINUTE + 1)) is Verdict.TOO_NEW
    assert verifier.verify(_hb(key=KEY, timestamp=NOW + ONE_MINUTE)) is Verdict.OK


def test_bad_signature_does_not_touch_replay_state():
    verifier = Verifier(KEY, clock=FakeClock())
    forged = _hb(key=OTHER_KEY, timestamp=NOW + 10**9)  # far future, wrong key
    assert verifier.verify(forged) is Verdict.BAD_SIGNATURE
    assert verifier.streams == {} and verifier.timestamp == 0
    assert verifier.verify(_hb(key=KEY, timestamp=NOW)) is Verdict.OK  # real sender not locked out
    tampered = bytearray(_hb(key=KEY, timestamp=NOW + 1))
    tampered[-1] ^= 0x01
    assert verifier.verify(bytes(tampered)) is Verdict.BAD_SIGNATURE
    assert verifier.verify(_hb()) is Verdict.UNSIGNED
    assert verifier.verify(b"\x00\x01") is Verdict.MALFORMED


def test_same_verdicts_as_pymavlink_on_valid_signatures():
    """Differential check of the replay / new-stream rules on well-signed frames."""
    rng = random.Random(9)
    ours = Verifier(KEY, clock=FakeClock())
    theirs = receiver(KEY, timestamp=NOW)
    base, verdicts = NOW, []
    for _ in range(400):
        base += rng.randint(0, ONE_MINUTE // 8)
        ts = base + rng.randint(-2 * ONE_MINUTE, ONE_MINUTE // 2)
        raw = _hb(sysid=rng.randint(1, 30), key=KEY, link_id=rng.randint(0, 3), timestamp=ts)
        try:
            theirs.parse_char(raw)
            accepted = True
        except dialect.MAVError:
            accepted = False
        verdicts.append(ours.verify(raw))
        assert (verdicts[-1] is Verdict.OK) == accepted
    counts = {v: verdicts.count(v) for v in set(verdicts)}
    assert min(counts.get(v, 0) for v in (Verdict.OK, Verdict.REPLAY, Verdict.TOO_OLD)) >= 20, counts
