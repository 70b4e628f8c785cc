"""type_mask semantics and replace_setpoint, checked by pymavlink's parser."""

from __future__ import annotations

import math
import random
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect

from mavguard.protocol import (
    CoordinateFrame,
    LocalProtocolError,
    RemoteProtocolError,
    SigningKeyRequired,
    build_frame,
    decode,
    parse_frame,
    replace_setpoint,
    setpoint_content,
    split,
    join,
)
from mavguard.protocol.messages import SetPositionTargetLocalNed

from .support import KEY, OTHER_KEY, f32, pack, parse_one

FIELDS = dialect.MAVLink_set_position_target_local_ned_message.fieldnames


def _setpoint(type_mask=2552, frame=1, **values):
    v = dict(time_boot_ms=123456, target_system=1, target_component=1, coordinate_frame=frame,
             type_mask=type_mask, x=1.5, y=-2.25, z=-10.0, vx=0.0, vy=0.0, vz=0.0,
             afx=0.0, afy=0.0, afz=0.0, yaw=0.75, yaw_rate=0.0)
    v.update(values)
    return dialect.MAVLink_set_position_target_local_ned_message(*[v[n] for n in FIELDS])


@pytest.mark.parametrize(
    "mask, present, force",
    [
        (2552, ("position", "yaw"), False),
        (3576, ("position",), False),
        (3527, ("velocity",), False),
        (3135, ("acceleration",), False),
        (3520, ("position", "velocity"), False),
        (3072, ("position", "velocity", "acceleration"), False),
        (0, ("position", "velocity", "acceleration", "yaw", "yaw_rate"), False),
        (0b010111000111, ("velocity", "yaw_rate"), False),
        (3135 | 0x200, ("acceleration",), True),
    ],
)
def test_common_masks(mask, present, force):
    sp = decode(parse_frame(pack(_setpoint(mask, vx=1.0, vy=2.0, vz=3.0, afx=4.0, afy=5.0, afz=6.0,
                                           yaw_rate=0.5))))
    content = setpoint_content(sp)
    assert content.present == present
    assert content.is_force is force
    assert content.has_position == ("position" in present)
    assert content.has_velocity == ("velocity" in present)
    assert content.has_acceleration == ("acceleration" in present)
    if "position" in present:
        assert content.position == (1.5, -2.25, -10.0)
    if "acceleration" in present:
        assert content.acceleration == (4.0, 5.0, 6.0)
    assert content.yaw == (0.75 if "yaw" in present else None)


def test_partial_axes_and_frames():
    # z position ignored, vz used: "hold altitude by velocity" style setpoint
    mask = 0x4 | 0x8 | 0x10 | 0x1C0 | 0xC00
    content = setpoint_content(decode(parse_frame(pack(_setpoint(mask, frame=7, vz=0.5)))))
    assert content.position == (1.5, -2.25, None) and not content.has_position
    assert content.velocity == (None, None, 0.5)
    assert content.frame is CoordinateFrame.LOCAL_OFFSET_NED and not content.is_absolute_local
    assert setpoint_content(decode(parse_frame(pack(_setpoint(frame=1))))).is_absolute_local
    odd = setpoint_content(decode(parse_frame(pack(_setpoint(0x1000 | 2552, frame=33)))))
    assert odd.frame == 33 and odd.other_bits == 0x1000


def _assert_same_except(new, old, changed):
    for name in FIELDS:
        if name in changed:
            continue
        a, b = getattr(new, name), getattr(old, name)
        if isinstance(a, float):
            assert struct.pack("<f", a) == struct.pack("<f", b), name
        else:
            assert a == b, name


@pytest.mark.parametrize("version", [1, 2])
def test_replace_round_trip_through_pymavlink(version):
    rng = random.Random(version)
    for i in range(50):
        mask = rng.choice([2552, 3576, 3527, 3135, 3520, 3072])
        orig = _setpoint(mask, frame=rng.choice([1, 7, 8, 9]), time_boot_ms=rng.randint(0, 2**32 - 1),
                         x=f32(rng.uniform(-50, 50)), vx=f32(rng.uniform(-5, 5)), yaw=float("nan"))
        raw = pack(orig, version=version, sysid=rng.randint(1, 254), compid=rng.randint(0, 255),
                   seq=rng.randint(0, 255))
        frame = parse_frame(raw)
        acc = tuple(f32(rng.uniform(-3, 3)) for _ in range(3))
        pos = tuple(f32(rng.uniform(-50, 50)) for _ in range(3)) if i % 2 else None
        new_raw = replace_setpoint(frame, position=pos, acceleration=acc)

        new = parse_one(new_raw)  # raises on a bad CRC
        head, old_head = new.get_header(), parse_one(raw).get_header()
        assert (head.srcSystem, head.srcComponent, head.seq) == (old_head.srcSystem, old_head.srcComponent,
                                                                  old_head.seq)
        assert new_raw[0] == raw[0]
        assert (new.afx, new.afy, new.afz) == acc
        expected_mask = mask & ~0x1C0 & ~0x200 & (~0x7 if pos else 0xFFFF)
        assert new.type_mask == expected_mask
        if pos:
            assert (new.x, new.y, new.z) == pos
        changed = {"afx", "afy", "afz", "type_mask"} | ({"x", "y", "z"} if pos else set())
        _assert_same_except(new, orig, changed)
        assert math.isnan(new.yaw)

        # byte-exact against pymavlink encoding the same message itself
        ref = _setpoint(expected_mask, frame=orig.coordinate_frame, time_boot_ms=orig.time_boot_ms,
                        x=pos[0] if pos else orig.x, y=pos[1] if pos else orig.y, z=pos[2] if pos else orig.z,
                        vx=orig.vx, afx=acc[0], afy=acc[1], afz=acc[2], yaw=float("nan"))
        assert new_raw == pack(ref, version=version, sysid=old_head.srcSystem,
                               compid=old_head.srcComponent, seq=old_head.seq)


def test_replace_inside_a_datagram():
    hb = pack(dialect.MAVLink_heartbeat_message(0, 6, 8, 0, 0, 3), seq=1)
    sp = pack(_setpoint(), seq=2)
    data = b"\x00\x01" + hb + sp + hb
    items = split(data)
    target = next(i for i in items if getattr(i, "msgid", None) == 84)
    out = join(items, {target: replace_setpoint(target, velocity=(1.0, 0.0, 0.0))})
    msgs = dialect.MAVLink(None)
    msgs.robust_parsing = True
    parsed = [m for m in msgs.parse_buffer(out) if m.get_type() != "BAD_DATA"]
    assert [m.get_type() for m in parsed] == ["HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "HEARTBEAT"]
    assert parsed[1].vx == 1.0 and parsed[1].type_mask == 2552 & ~0x38
    assert out.startswith(b"\x00\x01" + hb) and out.endswith(hb)


def test_replace_keeps_flags_and_unknown_extension_bytes():
    payload = SetPositionTargetLocalNed(1, 1, 2, 3, 0, 0, 0, 0, 0, 0, 0, 0, 2552, 1, 1, 1).to_payload()
    raw = build_frame(84, payload + b"\x09\x00\x0a", sysid=3, compid=4, seq=5, compat_flags=0x05)
    new_raw = replace_setpoint(raw, velocity=(0.5, 0.5, 0.5))
    new = parse_frame(new_raw)
    assert new.compat_flags == 0x05 and new.incompat_flags == 0
    assert new.payload[53:] == b"\x09\x00\x0a"
    assert parse_one(new_raw).vx == 0.5


def test_zero_truncation_of_rewritten_frame():
    raw = pack(_setpoint(2552, x=0.0, y=0.0, z=0.0, yaw=0.0, time_boot_ms=0, target_system=0,
                         target_component=0, frame=0))
    new_raw = replace_setpoint(raw, position=(0.0, 0.0, 0.0), type_mask=0)
    assert parse_frame(new_raw).payload_len == 1 and new_raw[1] == 1
    assert parse_one(new_raw).type_mask == 0


def test_explicit_type_mask():
    raw = pack(_setpoint(2552))
    new = parse_one(replace_setpoint(raw, position=(1, 2, 3), type_mask=3576))
    assert new.type_mask == 3576 and (new.x, new.y, new.z) == (1.0, 2.0, 3.0)
    with pytest.raises(LocalProtocolError):
        replace_setpoint(raw, velocity=(1, 2, 3), type_mask=3527 | 0x8)  # vx ignored but set
    with pytest.raises(LocalProtocolError):
        replace_setpoint(raw, type_mask=1 << 16)


@pytest.mark.parametrize("bad", [(float("nan"), 0, 0), (0, float("inf"), 0), (1e39, 0, 0), (1, 2), "abc"])
def test_invalid_vectors_refused(bad):
    with pytest.raises(LocalProtocolError):
        replace_setpoint(pack(_setpoint()), position=bad)


def test_not_a_setpoint_refused():
    with pytest.raises(LocalProtocolError):
        replace_setpoint(pack(dialect.MAVLink_heartbeat_message(0, 6, 8, 0, 0, 3)), position=(0, 0, 0))


def test_signed_setpoint_needs_key():
    raw = pack(_setpoint(), key=KEY, link_id=3, timestamp=10**12)
    with pytest.raises(SigningKeyRequired):
        replace_setpoint(raw, position=(0, 0, -5))
    assert issubclass(SigningKeyRequired, LocalProtocolError)


def test_signed_setpoint_resigned_with_key():
    ts = 10**12
    raw = pack(_setpoint(), key=KEY, link_id=3, timestamp=ts, seq=77)
    new_raw = replace_setpoint(raw, position=(0.0, 0.0, -5.0), signing_key=KEY)
    new = parse_one(new_raw, key=KEY, timestamp=ts)  # pymavlink with signing enabled
    assert new.get_signed() and new.get_link_id() == 3
    assert (new.x, new.y, new.z) == (0.0, 0.0, -5.0) and new.get_seq() == 77
    frame = parse_frame(new_raw)
    assert frame.timestamp == ts and frame.link_id == 3
    # a receiver holding another key rejects it
    with pytest.raises(dialect.MAVError, match="signature"):
        parse_one(new_raw, key=OTHER_KEY, timestamp=ts)


def test_forged_signed_setpoint_not_resigned():
    raw = pack(_setpoint(), key=OTHER_KEY, link_id=3, timestamp=10**12)
    with pytest.raises(RemoteProtocolError):
        replace_setpoint(raw, position=(0, 0, -5), signing_key=KEY)
