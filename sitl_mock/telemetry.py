"""The vehicle's telemetry: each MAVLink message it sends, built from its state on demand.

A mixin of ``vehicle.Vehicle``: ``self`` is the vehicle, whose state these methods read
and never change.  The stream scheduler (``Vehicle._emit_due``) builds each message as
it falls due; REQUEST_MESSAGE, GET_HOME_POSITION and the like (``commands``) build one
at once.  Every timestamp is on the vehicle clock; the states come from
``reported_state()`` (with telemetry noise) except where an autopilot reports its own
target (POSITION_TARGET_LOCAL_NED) or fixed facts (HEARTBEAT, SYS_STATUS, versions).
"""

from __future__ import annotations

import math
import struct
from typing import Sequence

from pymavlink.dialects.v20 import ardupilotmega as M

from .arducopter import setpoint_submode
from .dynamics import GRAVITY
from .faces import ArduPilotFace
from .location import ardupilot_offset
from .mavconst import ACC_BITS, AXIS_BITS, FRAME_LOCAL_NED, POS_BITS, VEL_BITS, YAW_BIT, YAW_RATE_BIT

NAN = float("nan")
STEP_US = 2000  # the vehicle's plant and controller step (vehicle.STEP_US; vehicle imports this module)

EARTH_RADIUS = 6378137.0

STREAMABLE = (
    M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT,
    M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_VFR_HUD, M.MAVLINK_MSG_ID_GPS_RAW_INT,
    M.MAVLINK_MSG_ID_SYSTEM_TIME,
)

SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
           | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
           | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_PREARM_CHECK)


class Telemetry:
    """The message builders of ``Vehicle`` (a mixin: ``self`` is the vehicle)."""

    def landed_state(self) -> int:
        if self.on_ground:
            return M.MAV_LANDED_STATE_ON_GROUND
        beh = self.face.behaviour(self.mode)
        if beh == "takeoff" or (beh == "external" and self.ramp is not None):
            return M.MAV_LANDED_STATE_TAKEOFF
        if beh == "land" or (beh == "rtl" and self.rtl_phase == "land"):
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def _latlon(self, p: Sequence[float]) -> tuple[int, int, int]:
        c = self.config
        lat = c.home_lat + math.degrees(p[0] / EARTH_RADIUS)
        lon = c.home_lon + math.degrees(p[1] / (EARTH_RADIUS * math.cos(math.radians(c.home_lat))))
        alt = c.home_alt + (self.home[2] - p[2])
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000))

    def _build(self, mid: int):
        enc = self.encoder.mav
        ms = (self.t_us // 1000) & 0xFFFFFFFF
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | self.face.base_mode_flags(self.mode)
            if self.armed:
                base |= M.MAV_MODE_FLAG_SAFETY_ARMED
            status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
            return enc.heartbeat_encode(M.MAV_TYPE_QUADROTOR, self.face.mav_autopilot, base,
                                        self.face.custom_mode(self.mode), status, 3)
        if mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            errors = min(self.decoder.errors, 65535)
            return enc.sys_status_encode(SENSORS, SENSORS, SENSORS, 250, 12150, -1, 100, 0, errors, 0, 0, 0, 0)
        if mid == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return enc.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state())
        if mid == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            unix_us = int((self._boot_wall + self.t) * 1e6)
            return enc.system_time_encode(unix_us, ms)
        if mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            uid = 0x4D4F434B00000000 | (self.sysid << 8) | self.compid
            return enc.autopilot_version_encode(self.face.capabilities(), self.face.flight_sw_version(), 0, 0, 0,
                                                [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x11, uid)
        if mid == M.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon, alt = self._latlon(self.home)
            return enc.home_position_encode(lat, lon, alt, self.home[0], self.home[1], self.home[2],
                                            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.t_us)
        if mid == M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            return self._position_target_local_ned(enc)
        if mid == M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT:
            return self._position_target_global_int(enc)
        s = self.reported_state()
        if mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return enc.local_position_ned_encode(ms, *s.position, *s.velocity)
        if mid == M.MAVLINK_MSG_ID_ATTITUDE:
            return enc.attitude_encode(ms, *s.attitude, *s.rates)
        if mid == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return enc.attitude_quaternion_encode(ms, *_quat(*s.attitude), *s.rates)
        if mid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = self._latlon(s.position)
            rel = int(round((self.home[2] - s.position[2]) * 1000))
            v = s.velocity
            hdg = int(round(math.degrees(s.attitude[2]) * 100)) % 36000
            return enc.global_position_int_encode(ms, lat, lon, alt, rel, _i16(v[0] * 100), _i16(v[1] * 100),
                                                  _i16(v[2] * 100), hdg)
        if mid == M.MAVLINK_MSG_ID_VFR_HUD:
            v = s.velocity
            gs = math.hypot(v[0], v[1])
            hdg = int(round(math.degrees(s.attitude[2]))) % 360
            thr = int(min(100, max(0, round(50 * s.thrust / (self.model_params.mass * GRAVITY))))) if self.armed else 0
            alt = self.config.home_alt + (self.home[2] - s.position[2])
            return enc.vfr_hud_encode(gs, gs, hdg, thr, alt, -v[2])
        if mid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt = self._latlon(s.position)
            v = s.velocity
            cog = int(round(math.degrees(math.atan2(v[1], v[0])) * 100)) % 36000
            return enc.gps_raw_int_encode(self.t_us, M.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 80, 110,
                                          int(math.hypot(v[0], v[1]) * 100) & 0xFFFF, cog, 12)
        return None


    # -- the echo: what the position controller executes ---------------------------------
    def _position_target_local_ned(self, enc):
        """POSITION_TARGET_LOCAL_NED as each autopilot makes it: what its position
        controller ran on at its last step (``plant.setpoint``, the controller's own
        targets), not what the last message asked for; None where the autopilot sends
        nothing (the stream then skips the message, as both autopilots' schedulers do)."""
        if isinstance(self.face, ArduPilotFace):
            return self._echo_ardupilot(enc)
        return self._echo_px4(enc)

    def _echo_px4(self, enc):
        """PX4 src/modules/mavlink/streams/POSITION_TARGET_LOCAL_NED.hpp
        ``MavlinkStreamPositionTargetLocalNed::send``: vehicle_local_position_setpoint as
        mc_pos_control published it (``PositionControl::getLocalPositionSetpoint``: _pos_sp
        as given, _vel_sp after ``_positionControl``, _acc_sp after ``_velocityControl``,
        _yaw_sp with NaN replaced by the heading, ``PositionControl::update``), NaN where
        a state was not controlled, each non-finite field's bit set in type_mask,
        time_boot_ms the topic's timestamp (the controller's last run), MAV_FRAME_LOCAL_NED.
        Nothing before the controller has run (``_pos_sp_sub.update`` false)."""
        sp = self.plant.setpoint
        cmd = getattr(self.plant, "command", None)
        stock = self.controller is not None
        if stock and cmd is None:
            return None
        p = sp.position if sp.position is not None else (NAN, NAN, NAN)
        if stock:
            # the PX4 controller's own velocity and acceleration setpoints (controller outputs)
            v = cmd.velocity_setpoint if cmd.velocity_setpoint is not None else (NAN, NAN, NAN)
            a = cmd.accel_demand
            yaw = sp.yaw if sp.yaw is not None else self.yaw
            yaw_rate = sp.yaw_rate if sp.yaw_rate is not None else 0.0
        else:
            # the paper's controller (Eq. 5) runs on the setpoint's own fields
            v = sp.velocity if sp.velocity is not None else (NAN, NAN, NAN)
            a = sp.acceleration if sp.acceleration is not None else (NAN, NAN, NAN)
            yaw = sp.yaw if sp.yaw is not None else NAN
            yaw_rate = sp.yaw_rate if sp.yaw_rate is not None else NAN
        mask = 0
        for group, bits in zip((p, v, a), AXIS_BITS):
            for c, bit in zip(group, bits):
                if not math.isfinite(c):
                    mask |= bit
        if not math.isfinite(yaw):
            mask |= YAW_BIT
        if not math.isfinite(yaw_rate):
            mask |= YAW_RATE_BIT
        ms = (max(0, self.t_us - STEP_US) // 1000) & 0xFFFFFFFF  # pos_sp.timestamp: the last run
        return enc.position_target_local_ned_encode(ms, FRAME_LOCAL_NED, mask, *p, *v, *a, yaw, yaw_rate)

    def _echo_ardupilot(self, enc):
        """ArduCopter/GCS_Mavlink.cpp ``GCS_MAVLINK_Copter::send_position_target_local_ned``:
        nothing unless the flight mode is a guided one (``in_guided_mode``); else by
        ``mode_guided.submode()``: TakeOff, WP, Pos -> the position target only (type_mask
        0x0DF8); PosVelAccel -> position, velocity, acceleration (0x0C00); VelAccel ->
        velocity, acceleration (0x0C07); Accel -> acceleration (0x0C3F).  The targets are
        ``ModeGuided::get_target_pos/vel/accel`` (guided_pos_target_cm and friends, which
        ``pva_control_run`` moves on by the target's own velocity and acceleration every
        loop: ``AC_PosControl::input_pos_vel_accel_xy/_z`` update them in place), in cm
        and NEU, sent as ``.tofloat() * 0.01`` (float32) with z negated; yaw and yaw_rate
        0; time_boot_ms ``AP_HAL::millis()`` (now)."""
        if self.face.behaviour(self.mode) != "external":
            return None
        sub, pos_cm, vel_cm, acc_cm = self._guided_target()
        zero = (0.0, 0.0, 0.0)
        pos = vel = acc = zero
        if sub == "Pos":
            mask = VEL_BITS | ACC_BITS | YAW_BIT | YAW_RATE_BIT
            pos = _cm_to_ned_m(pos_cm)
        elif sub == "PosVelAccel":
            mask = YAW_BIT | YAW_RATE_BIT
            pos, vel, acc = _cm_to_ned_m(pos_cm), _cm_to_ned_m(vel_cm), _cm_to_ned_m(acc_cm)
        elif sub == "VelAccel":
            mask = POS_BITS | YAW_BIT | YAW_RATE_BIT
            vel, acc = _cm_to_ned_m(vel_cm), _cm_to_ned_m(acc_cm)
        else:  # Accel
            mask = POS_BITS | VEL_BITS | YAW_BIT | YAW_RATE_BIT
            acc = _cm_to_ned_m(acc_cm)
        ms = (self.t_us // 1000) & 0xFFFFFFFF
        return enc.position_target_local_ned_encode(ms, FRAME_LOCAL_NED, mask, *pos, *vel, *acc, 0.0, 0.0)

    def _guided_target(self):
        """(sub-mode, pos, vel, acc) of ArduCopter's ModeGuided in NEU cm: the stock
        controller's guided targets (``ModeGuided::get_target_pos/vel/accel``), or for the
        paper's controller the setpoint it runs on, in the sub-mode GCS_Mavlink.cpp's
        type_mask rule gives it."""
        ctl = self.controller
        if ctl is not None and getattr(ctl, "submode", None) is not None:
            return ctl.submode, ctl._guided_pos, ctl._guided_vel, ctl._guided_acc
        sp = self.plant.setpoint
        zero = (0.0, 0.0, 0.0)
        return (setpoint_submode(sp) or "Pos", _neu_cm(sp.position if sp.position is not None else zero),
                _neu_cm(sp.velocity if sp.velocity is not None else zero),
                _neu_cm(sp.acceleration if sp.acceleration is not None else zero))

    def _position_target_global_int(self, enc):
        """PX4 has no such stream here (it is not in the mock's PX4 streams).  ArduCopter
        GCS_Mavlink.cpp ``GCS_MAVLINK_Copter::send_position_target_global_int``: nothing
        unless ``flightmode->get_wp(target)``; GUIDED's (mode_guided.cpp
        ``ModeGuided::get_wp``) is the Pos sub-mode's target only, as
        ``Location(guided_pos_target_cm.tofloat(), ABOVE_ORIGIN)`` (libraries/AP_Common/
        Location.cpp: the alt an int32 cm, lat / lng the EKF origin ``offset`` by x, y
        * 0.01 m), then ``change_alt_frame(ABSOLUTE)``; MAV_FRAME_GLOBAL, type_mask
        0xFFF8 (x, y, z only), alt ``target.alt * 0.01f``.  The mock's other modes' targets
        (its RTL / LAND profiles) are not reported."""
        if not isinstance(self.face, ArduPilotFace) or self.face.behaviour(self.mode) != "external":
            return None
        sub, pos_cm, _vel, _acc = self._guided_target()
        if sub != "Pos":
            return None
        x, y, z = (_f32(c) for c in pos_cm)
        o_lat, o_lng, o_alt_mm = self.origin_latlon()
        lat, lng = ardupilot_offset(o_lat, o_lng, x * 0.01, y * 0.01)
        alt_cm = int(z) + int(round(o_alt_mm / 10))  # set_alt_cm(int32), ABOVE_ORIGIN -> ABSOLUTE
        ms = (self.t_us // 1000) & 0xFFFFFFFF
        mask = 0xFFF8
        return enc.position_target_global_int_encode(ms, M.MAV_FRAME_GLOBAL, mask, lat, lng,
                                                     _f32(alt_cm * _CENTI), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                     0.0, 0.0)


_F32 = struct.Struct("<f")


def _f32(x: float) -> float:
    """x rounded to float32, as the firmware's float arithmetic rounds each result."""
    return _F32.unpack(_F32.pack(x))[0]


_CENTI = _f32(0.01)


def _cm_to_ned_m(v_cm) -> tuple[float, float, float]:
    """ArduCopter's ``Vector3p.tofloat() * 0.01`` (float32: each product rounded) with z
    negated (NEU cm -> NED m)."""
    x, y, z = (_f32(_f32(c) * _CENTI) for c in v_cm)
    return (x, y, -z)


def _neu_cm(v) -> list[float]:
    """NED m -> NEU cm, as GCS_Mavlink.cpp's ``pos_vector * 100.0f`` (float32)."""
    hundred = 100.0
    return [_f32(_f32(v[0]) * hundred), _f32(_f32(v[1]) * hundred), _f32(-_f32(v[2]) * hundred)]


def _i16(x: float) -> int:
    return int(max(-32768, min(32767, round(x))))


def _quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)
