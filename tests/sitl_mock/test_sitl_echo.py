"""The mock's echo of what its position controller runs on (POSITION_TARGET_LOCAL_NED / _GLOBAL_INT),
in memory: each face as its autopilot makes it (docs/sitl_mock.md, "The echo")."""

from __future__ import annotations

import math
import struct

from pymavlink.dialects.v20 import ardupilotmega as M

from sitl_mock.codec import Decoder
from sitl_mock.vehicle import STEP_US, Vehicle, VehicleConfig

NAN = float("nan")
POSVEL = 0b110111000000  # position + velocity, yaw ignored
POS_ONLY = 0b110111111000
VEL_ONLY = 0b110111000111
ECHO = M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED


def f32(x):
    return struct.unpack("<f", struct.pack("<f", x))[0]


class Gcs:
    def __init__(self, vehicle):
        self.v = vehicle
        self.mav = M.MAVLink(None, 255, 190)
        self.dec = Decoder()

    def send(self, msg):
        self.v.receive(bytes(msg.pack(self.mav)))
        return self.drain()

    def drain(self):
        out = []
        for b in self.v.take_outbox():
            out += self.dec.decode(b)
        return out

    def run(self, seconds):
        out = []
        for _ in range(int(round(seconds * 1e6 / STEP_US))):
            self.v.step()
            out += self.drain()
        return out

    def interval(self, mid, us):
        return self.send(self.mav.command_long_encode(1, 1, 511, 0, mid, us, 0, 0, 0, 0, 0))

    def setpoint(self, mask, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0)):
        return self.send(self.mav.set_position_target_local_ned_encode(0, 1, 1, 1, mask, *pos, *vel, *acc, 0.0, 0.0))


def vehicle(autopilot, plant=None, mode=None):
    mode = mode or ("offboard" if autopilot == "px4" else "guided")
    return Vehicle(VehicleConfig(autopilot=autopilot, plant=plant, airborne=True, initial_position=(0.0, 0.0, -5.0),
                                 initial_mode=mode))


def echoes(msgs):
    return [m for m in msgs if m.get_msgId() == ECHO]


def test_echo_comes_at_the_rate_asked_on_both_faces():
    for ap in ("px4", "ardupilot"):
        g = Gcs(vehicle(ap))
        g.interval(ECHO, 50000)  # 20 Hz
        g.setpoint(POSVEL, (1.0, 0.5, -5.0), (0.2, 0.0, 0.0))
        stamps = [m.time_boot_ms for m in echoes(g.run(2.0))]
        assert 39 <= len(stamps) <= 41, (ap, len(stamps))
        gaps = {b - a for a, b in zip(stamps, stamps[1:])}
        assert gaps == {50}, (ap, gaps)


def test_px4_echoes_its_position_setpoint_and_its_controllers_velocity():
    """POSITION_TARGET_LOCAL_NED.hpp: x, y, z the setpoint as given; vx.. the controller's _vel_sp
    (position P term + feed-forward), afx.. its _acc_sp: not the message's feed-forward."""
    g = Gcs(vehicle("px4"))
    g.interval(ECHO, 100000)
    g.setpoint(POSVEL, (3.0, -1.25, -6.0), (0.5, 0.0, 0.0))
    e = echoes(g.run(0.3))[-1]
    assert (e.x, e.y, e.z) == (3.0, -1.25, -6.0)
    assert e.type_mask & 0x1FF == 0  # position, velocity and acceleration all controlled
    assert abs(e.vx - 0.5) > 0.5  # MPC_XY_P (3 m away) + the 0.5 feed-forward, not 0.5
    assert e.coordinate_frame == 1
    # velocity only: position not controlled -> NaN and its bits; the velocity is the setpoint's
    g.setpoint(VEL_ONLY, vel=(0.75, 0.0, 0.0))
    e = echoes(g.run(0.3))[-1]
    assert e.type_mask & 0x7 == 0x7 and all(math.isnan(c) for c in (e.x, e.y, e.z))
    assert (e.vx, e.vy, e.vz) == (0.75, 0.0, 0.0)


def test_px4_echo_is_what_the_controller_ran_on_not_the_last_message():
    g = Gcs(vehicle("px4"))
    g.interval(ECHO, 2000)  # every step
    g.setpoint(POSVEL, (1.0, 0.0, -5.0))
    g.run(0.02)
    out = g.setpoint(POSVEL, (2.0, 0.0, -5.0))  # received between steps
    assert not echoes(out)
    first = echoes(g.run(0.002))[0]
    assert first.x == 2.0  # the next step ran on it, and its echo says so


def test_ardupilot_echo_only_in_guided_and_by_sub_mode():
    g = Gcs(vehicle("ardupilot", mode="loiter"))
    g.interval(ECHO, 100000)
    assert echoes(g.run(1.0)) == []  # send_position_target_local_ned: not in a guided mode
    g = Gcs(vehicle("ardupilot"))
    g.interval(ECHO, 100000)
    g.setpoint(POS_ONLY, (1.1, 2.2, -5.5))
    e = echoes(g.run(0.3))[-1]
    assert e.type_mask == 0x0DF8  # Pos: everything but the position ignored
    # the cm float32 round trip of GCS_Mavlink.cpp: x * 100.0f, then .tofloat() * 0.01f
    assert e.x == f32(f32(f32(1.1) * 100.0) * f32(0.01)) and abs(e.x - 1.1) < 3e-7
    assert (e.yaw, e.yaw_rate) == (0.0, 0.0)
    g.setpoint(VEL_ONLY, vel=(0.5, 0.0, 0.0))
    e = echoes(g.run(0.3))[-1]
    assert e.type_mask == 0x0C07 and (e.x, e.y, e.z) == (0.0, 0.0, 0.0) and abs(e.vx - 0.5) < 1e-6


def test_ardupilot_guided_target_moves_on_by_its_own_velocity():
    """pva_control_run: input_pos_vel_accel_xy moves guided_pos_target_cm on each loop, so the echo
    of a pos+vel target is p0 + v0 (t - t_arrival), whichever controller flies it."""
    for plant in (None, "paper"):
        g = Gcs(vehicle("ardupilot", plant))
        g.interval(ECHO, 2000)
        g.run(0.1)
        t0 = g.v.t
        g.setpoint(POSVEL, (1.0, 0.0, -5.0), (2.0, 0.0, 0.0))
        es = echoes(g.run(0.2))
        late = es[-1]
        assert late.type_mask == 0x0C00
        tau = late.time_boot_ms / 1000.0 - t0
        if plant is None:
            assert abs(late.x - (1.0 + 2.0 * tau)) < 2 * STEP_US * 1e-6 * 2.0 + 1e-5, (late.x, tau)
        else:  # the paper's controller runs on the setpoint as given: the target does not move
            assert late.x == f32(f32(100.0) * f32(0.01))


def test_ardupilot_ext_stat_carries_position_target_global_int_not_the_local_echo():
    g = Gcs(vehicle("ardupilot"))
    g.send(g.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_EXTENDED_STATUS, 5, 1))
    g.setpoint(POS_ONLY, (10.0, -20.0, -7.5))
    out = g.run(2.0)
    assert echoes(out) == []
    glob = [m for m in out if m.get_type() == "POSITION_TARGET_GLOBAL_INT"]
    assert 9 <= len(glob) <= 11
    m = glob[-1]
    assert m.coordinate_frame == M.MAV_FRAME_GLOBAL and m.type_mask == 0xFFF8
    lat0, lon0, alt0_mm = g.v.origin_latlon()
    # 10 m north, 20 m west of the origin: ~898 and ~-2652 in 1e-7 deg at 47.4 deg
    assert abs((m.lat_int - lat0) - 898) <= 1 and abs((m.lon_int - lon0) + 2652) <= 2
    assert abs(m.alt - (alt0_mm / 1000.0 + 7.5)) < 0.011  # cm, AMSL
    g.setpoint(POSVEL, (10.0, -20.0, -7.5), (0.5, 0, 0))
    assert not [m for m in g.run(1.0) if m.get_type() == "POSITION_TARGET_GLOBAL_INT"]  # get_wp: Pos only
