"""Frames the guard sends itself, checked against pymavlink."""

from __future__ import annotations

import random

import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect

from mavguard.protocol import (
    LocalProtocolError,
    Signer,
    command_long,
    encode_message,
    parse_frame,
    request_data_stream,
    set_message_interval,
    statustext_messages,
)

from .support import KEY, pack, parse_one, random_message, receiver


@pytest.mark.parametrize("version", [1, 2])
def test_encode_matches_pymavlink(version):
    rng = random.Random(version)
    for _ in range(200):
        msg = random_message(rng)
        if version == 1 and msg.get_msgId() > 255:
            continue
        ours = encode_message(msg, sysid=250, compid=191, seq=33, version=version)
        assert ours == pack(msg, version=version, sysid=250, compid=191, seq=33)


def test_encode_signed_accepted_by_pymavlink():
    signer = Signer(KEY, link_id=5, clock=lambda: 10**12)
    raw = encode_message(statustext_messages("guard: attack on x", 2)[0], sysid=1, compid=191, seq=4,
                         signer=signer)
    m = parse_one(raw, key=KEY, timestamp=10**12)
    assert m.get_signed() and m.text == "guard: attack on x" and m.severity == 2
    with pytest.raises(LocalProtocolError):
        encode_message(statustext_messages("x")[0], sysid=1, compid=1, seq=0, version=1, signer=signer)
    with pytest.raises(LocalProtocolError):
        encode_message(random_message(random.Random(0), dialect.mavlink_map[256]),  # SETUP_SIGNING
                       sysid=1, compid=1, seq=0, version=1)


def test_statustext_chunks():
    assert len(statustext_messages("x" * 50)) == 1
    text = "".join(chr(ord("a") + i % 26) for i in range(120))
    chunks = statustext_messages(text, 4, chunk_id=9)
    assert [c.chunk_seq for c in chunks] == [0, 1, 2] and {c.id for c in chunks} == {9}
    parser = receiver()
    got = [parser.parse_char(encode_message(c, sysid=1, compid=1, seq=i)) for i, c in enumerate(chunks)]
    assert "".join(m.text for m in got) == text
    exact = statustext_messages("y" * 100, 4)
    assert [len(c._text_raw) for c in exact] == [50, 50, 0]  # an empty chunk ends the text
    utf = statustext_messages("é" * 30)  # 60 bytes: a character is never split
    assert [len(c._text_raw) for c in utf] == [50, 10]
    with pytest.raises(LocalProtocolError):
        statustext_messages("x", 9)


def test_commands():
    m = parse_one(encode_message(set_message_interval(1, 1, 32, 20_000), sysid=255, compid=190, seq=1))
    assert (m.command, m.param1, m.param2, m.target_system) == (511, 32.0, 20000.0, 1)
    m = parse_one(encode_message(command_long(1, 1, 400, (1,)), sysid=255, compid=190, seq=2))
    assert (m.command, m.param1, m.param7) == (400, 1.0, 0.0)
    m = parse_one(encode_message(request_data_stream(1, 1, 6, 50), sysid=255, compid=190, seq=3))
    assert (m.req_stream_id, m.req_message_rate, m.start_stop) == (6, 50, 1)
    frame = parse_frame(encode_message(command_long(1, 1, 400), sysid=255, compid=190, seq=200))
    assert (frame.sysid, frame.compid, frame.seq, frame.msgid) == (255, 190, 200, 76)
    with pytest.raises(LocalProtocolError):
        command_long(1, 1, 400, range(8))
