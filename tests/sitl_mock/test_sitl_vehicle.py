"""The vehicle core, driven with byte strings (no sockets): faces, commands, setpoints,
parameters, streams, ground contact, setpoint loss, bad input, signing."""

import math
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from sitl_mock.attacks import DisturbanceSchedule, DisturbanceWindow
from sitl_mock.dynamics import Params
from sitl_mock.codec import Decoder
from sitl_mock.vehicle import STEP_US, Vehicle, VehicleConfig

NAN = math.nan
KEY = bytes(range(32))


class Ground:
    """A ground station talking to a Vehicle in memory."""

    def __init__(self, vehicle, sysid=255, compid=190, key=None, v1=False):
        self.v = vehicle
        self.mav = M.MAVLink(None, sysid, compid)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = vehicle.decoder.mav.signing.timestamp + 1
        self.dec = Decoder(key)
        self.v1 = v1
        self.inbox = []

    def pack(self, msg):
        b = msg.pack(self.mav, force_mavlink1=self.v1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return b

    def send(self, msg):
        self.v.receive(self.pack(msg))
        return self.drain()

    def drain(self):
        out = []
        for b in self.v.take_outbox():
            out += self.dec.decode(b)
        self.inbox += out
        return out

    def run(self, seconds):
        for _ in range(int(round(seconds * 1e6 / STEP_US))):
            self.v.step()
        return self.drain()

    def command(self, cmd, *params, ts=1, tc=1):
        p = list(params) + [NAN] * (7 - len(params))
        out = self.send(self.mav.command_long_encode(ts, tc, cmd, 0, *p))
        acks = [m for m in out if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        return acks[-1].result if acks else None

    def setpoint(self, mask, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0), yaw=0.0, frame=1):
        return self.send(self.mav.set_position_target_local_ned_encode(0, 1, 1, frame, mask, *pos, *vel,
                                                                       *acc, yaw, 0.0))


def px4(**kw):
    kw.setdefault("plant", "paper")  # these tests check the paper's vehicle behind the face
    return Vehicle(VehicleConfig(autopilot="px4", **kw))


def ardu(**kw):
    kw.setdefault("plant", "paper")
    return Vehicle(VehicleConfig(autopilot="ardupilot", **kw))


POS_ONLY = 2552  # MAVSDK set_position_ned: position + yaw
VEL_ONLY = 0b100111000111
POSVEL = 0b110111000000 | 0b000000000  # position + velocity, yaw ignored
POSVELACC = 0b110000000000
ACC_ONLY = 0b110000111111
POSACC = 0b110000111000


def heartbeat(g):
    g.drain()
    out = g.run(1.0)
    return [m for m in out if m.get_type() == "HEARTBEAT"][-1]


def test_px4_heartbeat_identity_and_modes():
    g = Ground(px4())
    hb = heartbeat(g)
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == (4 << 16) | (3 << 24)  # AUTO_LOITER
    assert g.command(400, 1) == M.MAV_RESULT_ACCEPTED
    hb = heartbeat(g)
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == M.MAV_STATE_ACTIVE


def test_ardupilot_heartbeat_identity_and_mode_numbers():
    g = Ground(ardu())
    hb = heartbeat(g)
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert hb.custom_mode == 0  # STABILIZE
    assert g.command(176, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == M.MAV_RESULT_ACCEPTED
    assert heartbeat(g).custom_mode == 4  # GUIDED
    # SET_MODE (pymavlink's set_mode for ArduPilot) works too, and is acknowledged
    out = g.send(g.mav.set_mode_encode(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5))
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_ACCEPTED]
    assert heartbeat(g).custom_mode == 5  # LOITER


def test_commands_acked_unsupported_not_silent_and_retries_not_deduplicated():
    g = Ground(px4())
    assert g.command(31000) == M.MAV_RESULT_UNSUPPORTED
    assert g.command(M.MAV_CMD_DO_SET_MODE, 1, 4, 4) == M.MAV_RESULT_UNSUPPORTED  # AUTO_MISSION: not modelled
    # the same command twice with the same confirmation: both answered
    assert g.command(400, 1) == M.MAV_RESULT_ACCEPTED
    assert g.command(400, 1) == M.MAV_RESULT_ACCEPTED
    # COMMAND_INT goes the same way
    out = g.send(g.mav.command_int_encode(1, 1, 0, 511, 0, 0, 32, 100000, NAN, NAN, 0, 0, NAN))
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_ACCEPTED]
    # not for us: ignored, no answer
    assert g.command(400, 0, ts=7) is None
    assert g.v.counters["not_for_us"] == 1


def test_request_message_and_capabilities():
    g = Ground(px4())
    g.command(520)
    av = [m for m in g.inbox if m.get_type() == "AUTOPILOT_VERSION"]
    assert av and av[0].capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    g.command(512, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert any(m.get_type() == "HOME_POSITION" for m in g.inbox)
    assert g.command(512, 9999) == M.MAV_RESULT_UNSUPPORTED


def test_px4_takeoff_offboard_square_corner_and_land_disarm():
    g = Ground(px4())
    assert g.command(22) == M.MAV_RESULT_DENIED  # disarmed
    assert g.command(400, 1) == M.MAV_RESULT_ACCEPTED
    assert g.command(22) == M.MAV_RESULT_ACCEPTED
    g.run(4.0)
    p = g.v.true_state.position
    assert g.v.mode == "hold" and abs(p[2] + 2.5) < 0.1  # MIS_TAKEOFF_ALT
    # OFFBOARD needs setpoints first
    assert g.command(176, 1, 6) == M.MAV_RESULT_DENIED
    g.setpoint(POS_ONLY, pos=(3, -2, -4))
    assert g.command(176, 1, 6) == M.MAV_RESULT_ACCEPTED
    for _ in range(300):  # the paper's gains: slowest closed-loop pole -0.42/s (z)
        g.setpoint(POS_ONLY, pos=(3, -2, -4))
        g.run(0.05)
    p = g.v.true_state.position
    assert math.dist(p, (3, -2, -4)) < 0.01
    assert g.command(21) == M.MAV_RESULT_ACCEPTED
    g.run(12.0)
    assert g.v.on_ground and not g.v.armed  # COM_DISARM_LAND
    texts = [m.text for m in g.inbox if m.get_type() == "STATUSTEXT"]
    assert "Takeoff detected" in texts and "Landing detected" in texts


def _px4_in_offboard() -> "Ground":
    """An airborne PX4 face in OFFBOARD on one position setpoint, at 5 m."""
    g = Ground(px4(airborne=True, initial_position=(0, 0, -5)))
    g.setpoint(POS_ONLY, pos=(1, 0, -5))
    assert g.command(176, 1, 6) == M.MAV_RESULT_ACCEPTED
    return g


def test_px4_offboard_loss_falls_back_to_hold_after_com_of_loss_t():
    g = _px4_in_offboard()
    g.run(0.9)
    assert g.v.mode == "offboard"
    g.run(0.3)  # 1.2 s since the last setpoint > COM_OF_LOSS_T = 1
    assert g.v.mode == "hold"
    assert any("offboard" in m.text for m in g.inbox if m.get_type() == "STATUSTEXT")


def test_px4_offboard_loss_clears_when_the_setpoints_come_back():
    # PX4's failsafe framework removes the mode fallback when its condition clears: the
    # vehicle flies OFFBOARD again without a mode command; a mode the user asks for ends it
    g = _px4_in_offboard()
    g.run(1.2)
    assert g.v.mode == "hold"
    g.setpoint(POS_ONLY, pos=(2, 0, -5))
    g.run(0.02)
    assert g.v.mode == "offboard" and g.v.external.position == (2, 0, -5)
    g.run(1.2)
    assert g.v.mode == "hold"
    assert g.command(176, 1, 4, 3) == M.MAV_RESULT_ACCEPTED  # the user's HOLD
    g.setpoint(POS_ONLY, pos=(3, 0, -5))
    g.run(0.1)
    assert g.v.mode == "hold"


def test_px4_type_masks():
    v = px4(airborne=True, initial_position=(0, 0, -5))
    g = Ground(v)
    g.setpoint(POSVELACC, pos=(1, 2, -3), vel=(0.1, 0.2, 0.3), acc=(0.5, 0, 0))
    assert v.external.position == (1, 2, -3) and v.external.velocity == pytest.approx((0.1, 0.2, 0.3))
    assert v.external.acceleration == (0.5, 0, 0)
    g.setpoint(VEL_ONLY, vel=(1, 0, 0))
    assert v.external.position is None and v.external.velocity == (1, 0, 0)
    g.setpoint(ACC_ONLY, acc=(0, 1, 0))
    assert v.external.position is None and v.external.velocity is None
    g.setpoint(POSACC, pos=(1, 1, -5), acc=(0, 0, 1))  # PX4 accepts position + acceleration
    assert v.external.acceleration == (0, 0, 1)
    before = v.counters["setpoints_rejected"]
    g.setpoint(0b110111111110, pos=(9, 9, 9))  # only x present: per-axis, not modelled -> rejected
    g.setpoint(ACC_ONLY | 0x200, acc=(1, 1, 1))  # force: rejected
    g.setpoint(2552, frame=M.MAV_FRAME_GLOBAL)  # not a local frame: rejected
    assert v.counters["setpoints_rejected"] == before + 3
    assert v.external.acceleration == (0, 0, 1)  # unchanged


def test_body_ned_is_rotated_by_yaw_into_local_ned():
    # ArduPilot (GCS_Mavlink.cpp): BODY_NED positions are offsets from the vehicle, rotated by yaw
    v = Vehicle(VehicleConfig(autopilot="ardupilot", plant="paper", airborne=True, initial_position=(1, 1, -5),
                              initial_yaw=math.pi / 2))
    g = Ground(v)
    g.setpoint(POS_ONLY | 0x400, pos=(2, 0, -1), vel=(1, 0, 0), frame=M.MAV_FRAME_BODY_NED)
    # body x (forward) is east at yaw 90 deg
    assert v.external.position == pytest.approx((1, 3, -6), abs=1e-9)
    g.setpoint(VEL_ONLY, vel=(1, 0, 0), frame=M.MAV_FRAME_BODY_NED)
    assert v.external.velocity == pytest.approx((0, 1, 0), abs=1e-9)
    # PX4 (mavlink_receiver.cpp): BODY_NED's position is ignored, the velocity rotated by the attitude
    v = px4(airborne=True, initial_position=(1, 1, -5), initial_yaw=math.pi / 2)
    g = Ground(v)
    before = v.counters["setpoints_rejected"]
    g.setpoint(POS_ONLY | 0x400, pos=(2, 0, -1), frame=M.MAV_FRAME_BODY_NED)
    assert v.counters["setpoints_rejected"] == before + 1
    g.setpoint(VEL_ONLY, vel=(1, 0, 0), frame=M.MAV_FRAME_BODY_NED)
    assert v.external.velocity == pytest.approx((0, 1, 0), abs=1e-9)


def test_ardupilot_guided_masks_timeout_and_invalid_stops():
    v = ardu(airborne=True, initial_position=(0, 0, -5))
    g = Ground(v)
    assert v.mode == "guided"
    g.setpoint(POSACC, pos=(5, 5, -5), acc=(1, 0, 0))  # not a GUIDED combination: stop
    assert v.external.position == pytest.approx(v.true_state.position) and v.external.velocity is None
    g.setpoint(0b110111111000 | 0b110, pos=(7, 0, -5))  # a mixed position group is ignored -> no field
    assert v.counters["setpoints_rejected"] == 2
    g.setpoint(VEL_ONLY, vel=(1, 0, 0))
    g.run(2.9)
    assert v.external.velocity == (1, 0, 0)
    g.run(0.2)  # GUID_TIMEOUT = 3 s for velocity control
    assert v.external.velocity is None and v.external.position is not None
    # position targets do not time out
    g.setpoint(POS_ONLY, pos=(2, 0, -5))
    g.run(6.0)
    assert math.dist(v.true_state.position, (2, 0, -5)) < 0.02
    # not in GUIDED: ignored
    g.command(176, 1, 5)
    g.setpoint(POS_ONLY, pos=(9, 9, -9))
    assert v.counters["setpoints_ignored"] == 1


def test_ardupilot_guided_takeoff_and_land():
    g = Ground(ardu())
    assert g.command(22, 0, 0, 0, 0, 0, 0, 3.0) == M.MAV_RESULT_FAILED  # not armed / not GUIDED
    g.command(176, 1, 4)
    assert g.command(400, 1) == M.MAV_RESULT_ACCEPTED
    assert g.command(22, 0, 0, 0, 0, 0, 0, 3.0) == M.MAV_RESULT_ACCEPTED
    g.run(6.0)
    assert abs(g.v.true_state.position[2] + 3.0) < 0.03 and g.v.mode == "guided"
    g.command(176, 1, 9)  # LAND
    g.run(10.0)
    assert g.v.on_ground and not g.v.armed


def test_params_px4_names_gains_and_bytewise_ints():
    v = px4()
    g = Ground(v)
    out = g.send(g.mav.param_request_list_encode(1, 1))
    vals = {m.param_id: m for m in out if m.get_type() == "PARAM_VALUE"}
    assert len(vals) == len(v.params) == vals["MPC_XY_P"].param_count
    kp, kv = Params().kp, Params().kv
    assert vals["MPC_XY_P"].param_value == pytest.approx(kp[0] / kv[0])
    assert vals["MPC_XY_VEL_P_ACC"].param_value == pytest.approx(kv[0])
    assert vals["MPC_Z_P"].param_value == pytest.approx(kp[2] / kv[2])
    assert vals["MPC_Z_VEL_P_ACC"].param_value == pytest.approx(kv[2])
    assert vals["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    sysid = vals["MAV_SYS_ID"]
    assert sysid.param_type == M.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", sysid.param_value))[0] == 1  # bytewise
    # setting a gain changes the controller: kp = MPC_XY_P * MPC_XY_VEL_P_ACC
    out = g.send(g.mav.param_set_encode(1, 1, b"MPC_XY_P", 1.0, M.MAV_PARAM_TYPE_REAL32))
    assert [m.param_value for m in out if m.get_type() == "PARAM_VALUE"] == [1.0]
    assert v.plant.params.kp == pytest.approx((8.0, 8.0, 6.0))
    out = g.send(g.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1))
    assert out == [] and v.counters["params_unknown"] == 1


def test_params_ardupilot_names_and_cast_encoding():
    v = ardu()
    g = Ground(v)
    g.drain()
    out = g.send(g.mav.param_request_read_encode(1, 1, b"PSC_VELZ_P", -1))
    assert out[0].param_value == pytest.approx(15.0)
    out = g.send(g.mav.param_request_read_encode(1, 1, b"SYSID_THISMAV", -1))
    assert out[0].param_value == 1.0 and out[0].param_type == M.MAV_PARAM_TYPE_INT16  # C cast
    g.send(g.mav.param_set_encode(1, 1, b"PSC_VELXY_P", 4.0, M.MAV_PARAM_TYPE_REAL32))
    assert v.plant.params.kv[:2] == (4.0, 4.0)
    assert v.plant.params.kp[:2] == pytest.approx((3.0, 3.0))  # PSC_POSXY_P * PSC_VELXY_P = 0.75 * 4


def lpn_times(msgs):
    return [m.time_boot_ms for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]


def test_px4_stream_rates_on_the_vehicle_clock():
    g = Ground(px4())
    ts = lpn_times(g.run(10.0))
    assert len(ts) == 10  # PX4 on a GCS link: LOCAL_POSITION_NED at 1 Hz
    assert g.command(511, 32, 20000) == M.MAV_RESULT_ACCEPTED
    g.inbox.clear()
    ts = lpn_times(g.run(10.0))
    assert len(ts) == 500
    assert {b - a for a, b in zip(ts, ts[1:])} == {20}  # exactly on the clock
    assert all(t % 20 == 0 for t in ts)
    assert g.command(511, 32, -1) == M.MAV_RESULT_ACCEPTED
    assert lpn_times(g.run(2.0)) == []
    assert g.command(511, 32, 0) == M.MAV_RESULT_ACCEPTED  # back to the default
    assert len(lpn_times(g.run(3.0))) == 3
    assert g.command(511, 12345, 1000) == M.MAV_RESULT_FAILED  # PX4 set_message_interval: no such stream


def test_ardupilot_streams_request_data_stream_and_srx():
    v = ardu()
    g = Ground(v)
    assert len(lpn_times(g.run(5.0))) == 10  # SR0_POSITION = 2 Hz
    g.send(g.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 50, 1))
    assert v.params.get("SR0_POSITION") == 50
    assert len(lpn_times(g.run(2.0))) == 100
    g.send(g.mav.param_set_encode(1, 1, b"SR0_POSITION", 10, M.MAV_PARAM_TYPE_INT16))
    assert len(lpn_times(g.run(2.0))) == 20
    g.send(g.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 0, 0))
    assert lpn_times(g.run(2.0)) == []


def test_position_target_reports_what_the_controller_tracks():
    g = Ground(px4(airborne=True))
    g.setpoint(POSVEL, pos=(1, 2, -3), vel=(0.5, 0, 0))
    g.command(176, 1, 6)
    g.command(511, M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 100000)
    tgt = [m for m in g.run(0.2) if m.get_type() == "POSITION_TARGET_LOCAL_NED"][-1]
    assert (tgt.x, tgt.y, tgt.z, tgt.vx) == (1, 2, -3, 0.5)
    assert not tgt.type_mask & 0x3F and tgt.type_mask & 0x1C0  # pos+vel present, acc absent


def test_noise_is_seeded_and_depends_only_on_vehicle_time():
    def samples(seed, extra_stream):
        g = Ground(px4(airborne=True, sigma_p=0.02, seed=seed))
        g.command(511, 32, 100000)
        if extra_stream:
            g.command(511, 33, 20000)
        return {m.time_boot_ms: m.x for m in g.run(2.0) if m.get_type() == "LOCAL_POSITION_NED"}

    a, b, c = samples(3, False), samples(3, True), samples(4, False)
    assert a == b and a != c
    assert 0.005 < max(abs(x) for x in a.values()) < 0.1


def test_disturbance_enters_through_d():
    sched = DisturbanceSchedule([DisturbanceWindow((0.5, 0.3, 0.4), 1.0)])
    v = px4(airborne=True, initial_position=(0, 0, -5), disturbances=sched, plant="point-mass")
    g = Ground(v)
    g.run(0.9)
    assert math.dist(v.true_state.position, (0, 0, -5)) < 1e-9
    g.run(25.0)
    # steady state of Eq. 5 + 16 under hold: kp e = d_v dd + kv d_p dd (per axis)
    prm = Params()
    for i, dd in enumerate((0.5, 0.3, 0.4)):
        expect = (prm.d_v[i] * dd + prm.kv[i] * prm.d_p[i] * dd) / prm.kp[i]
        assert v.true_state.position[i] - (0, 0, -5)[i] == pytest.approx(expect, rel=1e-3)


def test_garbage_is_counted_and_ignored():
    v = px4()
    g = Ground(v)
    good = g.pack(g.mav.heartbeat_encode(6, 8, 0, 0, 0))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    v.receive(b"\x00\x01\x02hello")
    v.receive(bytes(bad_crc))
    v.receive(good[:-3])  # truncated
    v.receive(b"")
    unknown = bytearray(good)
    unknown[7:10] = (0x42, 0x42, 0x00)  # msgid 16962: not in the dialect
    v.receive(bytes(unknown))
    v.receive(good + b"\xfd\xff")  # a valid frame, then the start of another
    c = v.decoder.counters
    assert c["bad_prefix"] == 1 and c["bad_crc"] == 1 and c["unknown"] == 1
    assert c["truncated"] == 2 and c["frames"] == 1 and c["datagrams"] == 6
    # MAVLink 1 frames are accepted too
    g1 = Ground(v, v1=True)
    assert g1.command(400, 1) == M.MAV_RESULT_ACCEPTED


def test_signing_rejects_unsigned_and_signs_what_it_sends():
    v = px4(signing_key=KEY)
    plain = Ground(v)
    assert plain.command(400, 1) is None  # unsigned: rejected, no answer
    assert v.decoder.counters["unsigned"] == 1 and not v.armed
    wrong = Ground(v, key=bytes(32))
    assert wrong.command(400, 1) is None
    assert v.decoder.counters["bad_signature"] == 1
    signed = Ground(v, key=KEY)
    assert signed.command(400, 1) == M.MAV_RESULT_ACCEPTED
    assert all(m._signed for m in signed.inbox)


def test_ground_start_rejects_underground_and_airborne_start_is_armed():
    with pytest.raises(ValueError):
        px4(initial_position=(0, 0, 1))
    v = ardu(airborne=True, initial_position=(1, 2, -3))
    assert v.armed and v.mode == "guided" and not v.on_ground
    g = Ground(v)
    g.run(2.0)
    assert math.dist(v.true_state.position, (1, 2, -3)) < 1e-6
    v = px4(ground_z=None)  # no ground: the paper's plant, hovering
    assert v.armed and not v.on_ground


def test_absurd_setpoints_are_refused_and_a_diverged_plant_is_reset_not_fatal():
    v = px4(airborne=True, initial_position=(0, 0, -5))
    g = Ground(v)
    g.setpoint(POS_ONLY, pos=(1e30, 0, -5))
    g.setpoint(VEL_ONLY, vel=(0, 1e9, 0))
    assert v.counters["setpoints_rejected"] == 2 and v.external is None
    # force the state to blow up: the vehicle survives, reset at home on the ground
    v.plant._v[0] = math.inf
    g.run(0.1)
    assert v.counters["diverged"] == 1 and v.on_ground and not v.armed
    assert all(math.isfinite(c) for c in v.true_state.position)
    assert any("diverged" in m.text for m in g.inbox if m.get_type() == "STATUSTEXT")


def test_px4_booted_in_offboard_waits_com_of_loss_t_for_setpoints():
    v = px4(airborne=True, initial_mode="offboard", param_overrides={"COM_OF_LOSS_T": 2.0})
    g = Ground(v)
    g.run(1.5)
    assert v.mode == "offboard"
    g.setpoint(POS_ONLY, pos=(0, 0, -5))
    g.run(1.9)
    assert v.mode == "offboard"
    g.run(0.2)
    assert v.mode == "hold"


def test_ardupilot_stock_controller_takes_off_on_nav_takeoff():
    # the stock ArduCopter controller (plant "arducopter"): NAV_TAKEOFF in GUIDED climbs to
    # the altitude above home and holds it, as _AutoTakeoff::run does; before, its shaped
    # demand at rest never pointed up and the vehicle stayed on the ground until DISARM_DELAY
    g = Ground(Vehicle(VehicleConfig(autopilot="ardupilot", plant="arducopter")))
    g.command(176, 1, 4)
    assert g.command(400, 1) == M.MAV_RESULT_ACCEPTED
    assert g.command(22, 0, 0, 0, NAN, NAN, NAN, 4.0) == M.MAV_RESULT_ACCEPTED
    assert not g.v.on_ground
    g.run(8.0)
    s = g.v.true_state
    assert abs(s.position[2] + 4.0) < 0.05 and math.hypot(s.position[0], s.position[1]) < 0.02
    assert abs(s.velocity[2]) < 0.05 and g.v.armed and g.v.mode == "guided"
    assert g.command(22, 0, 0, 0, NAN, NAN, NAN, 6.0) == M.MAV_RESULT_FAILED  # not from the air
    g.command(176, 1, 9)  # LAND
    g.run(12.0)
    assert g.v.on_ground and not g.v.armed
