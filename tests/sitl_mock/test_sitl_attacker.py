"""The attacker core, driven with byte strings: what it rewrites, what it leaves alone,
how it re-packs, its vehicle clock, and signing."""


import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from sitl_mock.attacker import Attacker, VehicleClock, split_frames
from sitl_mock.attacks import Bias, Hybrid, Step
from sitl_mock.codec import Decoder
from sitl_mock.vehicle import Vehicle, VehicleConfig

KEY = bytes(range(32))


class FakeWall:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def sender(sysid=255, compid=190, key=None):
    mav = M.MAVLink(None, sysid, compid)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = 10**12
        mav.signing.link_id = 3
    return mav


def pack(mav, msg, v1=False):
    b = msg.pack(mav, force_mavlink1=v1)
    mav.seq = (mav.seq + 1) % 256
    return b


def setpoint(mav, mask, pos=(1.0, 2.0, -3.0), vel=(0.5, 0.0, 0.0), acc=(0.0, 0.1, 0.0), frame=1, v1=False):
    return pack(mav, mav.set_position_target_local_ned_encode(1234, 1, 1, frame, mask, *pos, *vel, *acc, 0.0, 0.0),
                v1=v1)


def attime(atk, wall, t_vehicle):
    """Feed the attacker an ATTITUDE sample at vehicle time t_vehicle."""
    veh = sender(1, 1)
    atk.wall.t = wall
    atk.from_downstream(pack(veh, veh.attitude_encode(int(t_vehicle * 1000), 0, 0, 0, 0, 0, 0)))


def decode(data):
    msgs = Decoder().decode(data)
    assert len(msgs) == 1
    return msgs[0]


def make(attack, **kw):
    wall = FakeWall()
    atk = Attacker(attack, wall=wall, **kw)
    return atk, wall


def test_split_frames_finds_frames_and_garbage():
    mav = sender()
    a = pack(mav, mav.heartbeat_encode(6, 8, 0, 0, 0))
    b = setpoint(mav, 2552)
    c = pack(mav, mav.heartbeat_encode(6, 8, 0, 0, 0), v1=True)
    data = b"xx" + a + b + c + a[:5]
    pieces = split_frames(data)
    assert [p[2] for p in pieces] == [None, 0, 84, 0, None]
    assert b"".join(data[s:e] for s, e, _ in pieces) == data


def test_bias_rewrites_present_fields_consistently_and_keeps_header():
    atk, wall = make(Bias((0.5, 0.6, 0.0), (5.0, 5.0, 5.0), onset=2.0))
    mav = sender()
    mask = 0b110000000000  # position, velocity and acceleration present
    before = setpoint(mav, mask)
    attime(atk, 100.0, 1.0)
    assert atk.from_upstream(before) == before  # before onset: byte for byte
    attime(atk, 101.0, 5.0)
    out = atk.from_upstream(setpoint(mav, mask))
    m = decode(out)  # valid CRC
    d, dd, ddd = Bias((0.5, 0.6, 0.0), (5.0, 5.0, 5.0), onset=2.0).at(5.0)
    assert (m.x, m.y, m.z) == pytest.approx((1 + d[0], 2 + d[1], -3 + d[2]), abs=1e-5)
    assert (m.vx, m.vy, m.vz) == pytest.approx((0.5 + dd[0], dd[1], dd[2]), abs=1e-5)
    assert (m.afx, m.afy, m.afz) == pytest.approx((ddd[0], 0.1 + ddd[1], ddd[2]), abs=1e-5)
    assert (m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) == (255, 190, 1)
    assert (m.type_mask, m.coordinate_frame, m.time_boot_ms) == (mask, 1, 1234)
    assert atk.counters["setpoints_tampered"] == 1 and atk.counters["setpoints_before_onset"] == 1


def test_absent_fields_stay_absent_and_per_axis_masks_are_respected():
    atk, wall = make(Step((1.0, 2.0, 3.0), onset=0.0))
    attime(atk, 100.0, 1.0)
    mav = sender()
    mask = 2552 | 0b100  # x, y position only (z masked), no velocity or acceleration
    m = decode(atk.from_upstream(setpoint(mav, mask)))
    assert (m.x, m.y, m.z) == (2.0, 4.0, -3.0)
    assert (m.vx, m.afy) == (0.5, pytest.approx(0.1))  # absent: untouched


def test_other_frames_bad_crc_and_other_messages_pass_unchanged():
    atk, wall = make(Step((1.0, 0.0, 0.0), onset=0.0))
    attime(atk, 100.0, 1.0)
    mav = sender()
    body = setpoint(mav, 2552, frame=M.MAV_FRAME_BODY_NED)
    assert atk.from_upstream(body) == body
    bad = bytearray(setpoint(mav, 2552))
    bad[-2] ^= 0x55
    assert atk.from_upstream(bytes(bad)) == bytes(bad)
    other = pack(mav, mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    assert atk.from_upstream(other) == other
    garbage = b"\xfd\x10garbage"
    assert atk.from_upstream(garbage) == garbage
    c = atk.counters
    assert c["setpoints_other_frame"] == 1 and c["setpoints_bad"] == 1 and c["setpoints_tampered"] == 0


def test_mixed_datagram_only_the_setpoint_changes():
    atk, wall = make(Step((1.0, 0.0, 0.0), onset=0.0))
    attime(atk, 100.0, 1.0)
    mav = sender()
    hb = pack(mav, mav.heartbeat_encode(6, 8, 0, 0, 0))
    sp = setpoint(mav, 2552)
    out = atk.from_upstream(hb + sp + hb)
    assert out.startswith(hb) and out.endswith(hb)
    msgs = Decoder().decode(out)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "HEARTBEAT"]
    assert msgs[1].x == 2.0


def test_mavlink1_setpoint_is_repacked_as_mavlink1():
    atk, wall = make(Step((1.0, 0.0, 0.0), onset=0.0))
    attime(atk, 100.0, 1.0)
    out = atk.from_upstream(setpoint(sender(), 2552, v1=True))
    assert out[0] == M.PROTOCOL_MARKER_V1
    assert decode(out).x == 2.0


def test_vehicle_clock_extrapolates_at_the_measured_rate():
    clock = VehicleClock(speed_hint=1.0)
    assert clock.now(0.0) is None
    for k in range(20):  # vehicle at 5x: 0.5 s of vehicle time every 0.1 s of wall time
        clock.observe(10.0 + 0.5 * k, 50.0 + 0.1 * k)
    assert clock.rate == pytest.approx(5.0)
    assert clock.now(50.0 + 1.9 + 0.05) == pytest.approx(10.0 + 9.5 + 0.25)
    clock.observe(0.2, 60.0)  # the vehicle rebooted
    assert clock.resets == 1 and clock.now(60.0) == pytest.approx(0.2)


def test_no_telemetry_no_clock_no_tampering():
    atk, wall = make(Step((1.0, 0.0, 0.0), onset=0.0))
    sp = setpoint(sender(), 2552)
    assert atk.from_upstream(sp) == sp
    assert atk.counters["setpoints_no_clock"] == 1


def test_hybrid_log_records_original_tampered_and_delta():
    log = []
    attack = Hybrid(onset=1.0)
    atk, wall = make(attack, log=log.append)
    attime(atk, 100.0, 3.0)
    wall.t = 100.2  # 0.2 s later at the default rate 1
    atk.from_upstream(setpoint(sender(), 2552))
    (rec,) = log
    assert rec["t"] == pytest.approx(3.2)
    d = attack.at(3.2)[0]
    assert rec["delta"] == pytest.approx(list(d))
    assert rec["original"] == {"x": 1.0, "y": 2.0, "z": -3.0}
    for i, k in enumerate("xyz"):
        assert rec["tampered"][k] == pytest.approx(rec["original"][k] + d[i], abs=1e-5)


def _vehicle_with_key():
    return Vehicle(VehicleConfig(autopilot="px4", plant="paper", airborne=True, signing_key=KEY))


def test_signed_setpoint_tampered_without_key_is_rejected_by_a_signing_vehicle():
    atk, wall = make(Step((1.0, 0.0, 0.0), onset=0.0))
    attime(atk, 100.0, 1.0)
    v = _vehicle_with_key()
    gcs = sender(key=KEY)
    gcs.signing.timestamp = v.decoder.mav.signing.timestamp + 10
    out = atk.from_upstream(setpoint(gcs, 2552))
    assert atk.counters["setpoints_unsignable"] == 1
    v.receive(out)
    assert v.decoder.counters["bad_signature"] == 1 and v.external is None
    # the untampered stream still gets through
    v.receive(setpoint(gcs, 2552))
    assert v.external.position == (1.0, 2.0, -3.0)


def test_attacker_holding_the_key_resigns_and_the_vehicle_accepts():
    atk, wall = make(Step((1.0, 0.0, 0.0), onset=0.0), signing_key=KEY)
    attime(atk, 100.0, 1.0)
    v = _vehicle_with_key()
    gcs = sender(key=KEY)
    gcs.signing.timestamp = v.decoder.mav.signing.timestamp + 10
    v.receive(atk.from_upstream(setpoint(gcs, 2552)))
    assert v.decoder.counters["bad_signature"] == 0
    assert v.external.position == (2.0, 2.0, -3.0)
