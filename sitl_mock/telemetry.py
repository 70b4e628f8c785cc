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
from typing import Sequence

from pymavlink.dialects.v20 import ardupilotmega as M

from .dynamics import GRAVITY
from .mavconst import ACC_BITS, FRAME_LOCAL_NED, POS_BITS, VEL_BITS, YAW_BIT, YAW_RATE_BIT

EARTH_RADIUS = 6378137.0

STREAMABLE = (
    M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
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
            sp = self._control_setpoint()
            mask = 0
            p = sp.position
            v = sp.velocity
            a = sp.acceleration
            if p is None:
                mask |= POS_BITS
                p = (0.0, 0.0, 0.0)
            if v is None:
                mask |= VEL_BITS
                v = (0.0, 0.0, 0.0)
            if a is None:
                mask |= ACC_BITS
                a = (0.0, 0.0, 0.0)
            yaw = sp.yaw
            if yaw is None:
                mask |= YAW_BIT
                yaw = 0.0
            mask |= YAW_RATE_BIT
            return enc.position_target_local_ned_encode(ms, FRAME_LOCAL_NED, mask, *p, *v, *a, yaw, 0.0)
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


def _i16(x: float) -> int:
    return int(max(-32768, min(32767, round(x))))


def _quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)
