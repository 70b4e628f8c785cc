"""Struct decoders against pymavlink's encoder and definitions."""

from __future__ import annotations

import math
import random
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect

from mavguard.protocol import (
    DECODERS,
    LocalProtocolError,
    RemoteProtocolError,
    Statustext,
    decode,
    decode_payload,
    frames,
    parse_frame,
)

from .support import fabricate_v2, pack, parse_one, random_message

GUARD_IDS = [0, 2, 22, 30, 32, 77, 84, 85, 253]


def test_decoders_cover_the_guard_ids():
    assert sorted(DECODERS) == GUARD_IDS


@pytest.mark.parametrize("msgid", GUARD_IDS)
def test_definition_matches_pymavlink(msgid):
    ours, ref = DECODERS[msgid], dialect.mavlink_map[msgid]
    assert ours.NAME == ref.msgname
    assert ours.CRC_EXTRA == ref.crc_extra
    assert ours._STRUCT.format == ref.unpacker.format
    assert list(ours.__slots__) == ref.ordered_fieldnames


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return struct.pack("<f", a) == struct.pack("<f", b) or (math.isnan(a) and math.isnan(b))
    return a == b


@pytest.mark.parametrize("msgid", GUARD_IDS)
@pytest.mark.parametrize("version", [1, 2])
def test_decode_round_trip_random_values(msgid, version):
    rng = random.Random(msgid * 10 + version)
    cls = dialect.mavlink_map[msgid]
    for i in range(200):
        msg = random_message(rng, cls)
        if i % 17 == 0 and "x" in cls.fieldnames:
            msg.x = float("nan")  # MAVSDK sends NaN in ignored setpoint fields
        raw = pack(msg, version=version, seq=i % 256)
        ref = parse_one(raw)
        (frame,) = frames(raw)
        ours = decode(frame)
        assert type(ours) is DECODERS[msgid]
        for name in cls.fieldnames:
            assert _same(getattr(ours, name), getattr(ref, name)), (name, ours, ref)
        # and back: our full payload is pymavlink's full payload
        assert ours.to_payload().rstrip(b"\x00") == raw[10 if version == 2 else 6 : -2].rstrip(b"\x00")


def test_v1_without_extensions_pads():
    """A MAVLink 1 sender of the old definition omits COMMAND_ACK's extensions."""
    raw = pack(dialect.MAVLink_command_ack_message(400, 4, 0, 0, 0, 0), version=1)
    short = bytes((0xFE, 3)) + raw[2:6] + raw[6:9]
    from mavguard.protocol.crc import frame_crc

    crc = frame_crc(short[1:], 143)
    frame = parse_frame(short + struct.pack("<H", crc))
    ack = decode(frame)
    assert (ack.command, ack.result, ack.progress, ack.target_system) == (400, 4, 0, 0)


def test_longer_payload_than_known_is_cut():
    payload = struct.pack("<Iffffff", 5, 1, 2, 3, 4, 5, 6) + b"\x07\x08"
    msg = decode_payload(32, payload)
    assert (msg.time_boot_ms, msg.x, msg.vz) == (5, 1.0, 6.0)


def test_strings():
    raw = pack(dialect.MAVLink_statustext_message(3, b"guard: attack detected", 0, 0))
    st = decode(parse_frame(raw))
    assert st == Statustext(3, "guard: attack detected", 0, 0)
    full = pack(dialect.MAVLink_param_value_message(b"MPC_XY_VEL_P_ACC", 1.8, 9, 900, 12))
    pv = decode(parse_frame(full))
    assert pv.param_id == "MPC_XY_VEL_P_ACC" and (pv.param_type, pv.param_count, pv.param_index) == (9, 900, 12)
    with pytest.raises(LocalProtocolError):
        Statustext(3, "x" * 51).to_payload()


def test_decode_ignores_other_ids_and_checks_unverified_crc():
    raw = pack(dialect.MAVLink_sys_status_message(*[0] * 13))
    assert decode(parse_frame(raw)) is None
    assert decode_payload(1, b"") is None
    # a frame split with a table lacking msgid 32 is checked by the decoder itself
    good = pack(dialect.MAVLink_local_position_ned_message(1, 2, 3, 4, 5, 6, 7))
    (frame,) = frames(good, crc_extra={})
    assert decode(frame).x == 2.0
    bad = fabricate_v2(32, good[10:-2], crc=0xBEEF)
    (frame,) = frames(bad, crc_extra={})
    with pytest.raises(RemoteProtocolError):
        decode(frame)


def test_decoded_messages_are_frozen():
    msg = decode_payload(30, bytes(28))
    with pytest.raises(AttributeError):
        msg.roll = 1.0
