"""How the vehicle answers what it receives: setpoints, commands, mode requests, parameters.

A mixin of ``vehicle.Vehicle``: ``self`` is the vehicle.  ``Vehicle.receive`` decodes a
datagram and hands each message to ``_handle``, which checks it is addressed to us and
dispatches it here; the answers (COMMAND_ACK, PARAM_VALUE, ...) go through
``Vehicle._send``.  What a command does to the flight (arming, modes, takeoff) is the
vehicle's (``arm``, ``disarm``, ``request_mode``); this module reads the messages'
fields, applies each face's rules to them, and answers.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from .arducopter import guided_submode
from .codec import text_field
from .dynamics import Setpoint
from .faces import ArduPilotFace, Px4Face
from .mavconst import (ACC_BITS, FORCE_BIT, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED, FRAME_LOCAL_NED, LOCAL_FRAMES,
                       POS_BITS, VEL_BITS, YAW_BIT)
from .location import ardupilot_vector_from_origin_ne, check_latlng, px4_project
from .params import Param
from .ramp import Ramp
from .telemetry import STREAMABLE

FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: force (disarm in flight)
# Setpoints beyond these are refused as out of range (a quadrotor, not a rocket).
SANE_POSITION = 1.0e5  # m
SANE_VELOCITY = 100.0  # m/s
SANE_ACCEL = 100.0  # m/s^2
MSG_SETPOINT_GLOBAL = M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT  # 86


def _dcm(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body to NED (ZYX Euler angles): PX4's Dcmf of the attitude quaternion."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array(((cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy),
                     (cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy),
                     (-sp, sr * cp, cr * cp)))


class Commands:
    """The message handlers of ``Vehicle`` (a mixin: ``self`` is the vehicle)."""

    def _for_us(self, ts: int, tc: Optional[int]) -> bool:
        if ts not in (0, self.sysid):
            return False
        if tc is not None and tc not in (0, self.compid):
            return False
        return True

    def _handle(self, m) -> None:
        mid = m.get_msgId()
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            return
        if mid in (M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, MSG_SETPOINT_GLOBAL):
            return self._on_setpoint(m)
        if mid == M.MAVLINK_MSG_ID_COMMAND_LONG:
            if not self._for_us(m.target_system, m.target_component):
                self.counters["not_for_us"] += 1
                return
            p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
            return self._on_command(m, m.command, p, False)
        if mid == M.MAVLINK_MSG_ID_COMMAND_INT:
            if not self._for_us(m.target_system, m.target_component):
                self.counters["not_for_us"] += 1
                return
            p = (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z)
            return self._on_command(m, m.command, p, True)
        if mid == M.MAVLINK_MSG_ID_SET_MODE:
            if m.target_system not in (0, self.sysid):
                self.counters["not_for_us"] += 1
                return
            res = self._set_mode(m.base_mode, m.custom_mode)
            self._ack(m, M.MAVLINK_MSG_ID_SET_MODE, res)
            return
        if mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            if self._for_us(m.target_system, m.target_component):
                for i in range(len(self.params)):
                    self._send_param(self.params.by_index(i))
            return
        if mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if not self._for_us(m.target_system, m.target_component):
                return
            p = self.params.by_index(m.param_index) if m.param_index >= 0 else \
                self.params.lookup(text_field(m.param_id))
            if p is None:
                self.counters["params_unknown"] += 1
            else:
                self._send_param(p)
            return
        if mid == M.MAVLINK_MSG_ID_PARAM_SET:
            if not self._for_us(m.target_system, m.target_component):
                return
            p = self.params.lookup(text_field(m.param_id))
            if p is None:
                self.counters["params_unknown"] += 1
                return
            try:
                self.params.set(p.name, self.params.decode(p, m.param_value, m.param_type))
            except ValueError:
                pass  # answer with the value kept, as autopilots do
            self._send_param(p)
            return
        if mid == M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM:
            # PX4 ignores it (mavlink_receiver.cpp: "REQUEST_DATA_STREAM is deprecated, please
            # use SET_MESSAGE_INTERVAL instead"); ArduPilot: _on_request_data_stream
            if isinstance(self.face, ArduPilotFace) and self._for_us(m.target_system, m.target_component):
                self._on_request_data_stream(m)
            return
        if mid == M.MAVLINK_MSG_ID_TIMESYNC:
            if m.tc1 == 0:
                self._send(self.encoder.mav.timesync_encode(self.t_us * 1000, m.ts1))
            return
        if mid == M.MAVLINK_MSG_ID_PING:
            if m.target_system == 0 and m.target_component == 0:
                self._send(self.encoder.mav.ping_encode(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent()))
            return
        self.counters["messages_ignored"] += 1

    # setpoints --------------------------------------------------------------------------
    def _on_setpoint(self, m) -> None:
        """SET_POSITION_TARGET_LOCAL_NED and SET_POSITION_TARGET_GLOBAL_INT, with each face's
        rules (``_parse_setpoint``).  Neither autopilot answers a setpoint with a COMMAND_ACK;
        PX4 says why it dropped one in a STATUSTEXT (mavlink_log_critical), ArduPilot says
        nothing and stops (``copter.mode_guided.init(true)``) or, for a goto whose altitude
        it cannot resolve, keeps the target it had."""
        if not self._for_us(m.target_system, m.target_component):
            self.counters["not_for_us"] += 1
            return
        is_ap = isinstance(self.face, ArduPilotFace)
        in_ext = self.face.behaviour(self.mode) == "external"
        if is_ap and not in_ext:  # GCS_Mavlink.cpp: "exit if vehicle is not in Guided mode"
            sp, kind, reason, outcome = None, "", "not in GUIDED", "ignored"
        else:
            sp, kind, reason, outcome = self._parse_setpoint(m)
        if outcome == "ignored":
            accepted = False
            self.counters["setpoints_ignored"] += 1
        elif sp is None:
            accepted = False
            self.counters["setpoints_rejected"] += 1
            if outcome == "stop":
                self._guided_stop(reason)  # ArduCopter: "input is not valid so stop"
            elif outcome.startswith("text:"):
                self.statustext(outcome[5:], M.MAV_SEVERITY_CRITICAL)
        else:
            accepted = True
            self.counters["setpoints"] += 1
            self.external = sp
            self.external_kind = kind
            self.last_external_t = self.t
            if is_ap:
                self.ramp = None  # a new target ends a GUIDED takeoff
        log = self.config.setpoint_log
        if log is not None:
            rec = {"t": round(self.t, 6), "sysid": m.get_srcSystem(), "compid": m.get_srcComponent(),
                   "seq": m.get_seq(), "msg": m.get_type(), "time_boot_ms": m.time_boot_ms,
                   "frame": m.coordinate_frame, "type_mask": m.type_mask, "accepted": accepted, "mode": self.mode}
            names = ("lat_int", "lon_int", "alt") if m.get_msgId() == MSG_SETPOINT_GLOBAL else ("x", "y", "z")
            for name in names + ("vx", "vy", "vz", "afx", "afy", "afz", "yaw"):
                rec[name] = getattr(m, name)
            if sp is not None and sp.position is not None:
                rec["local_position"] = [round(c, 6) for c in sp.position]
            if reason:
                rec["reason"] = reason
            log(rec)

    def origin_latlon(self) -> tuple[int, int, int]:
        """The local frame's origin (GPS_GLOBAL_ORIGIN): lat, lon 1e-7 deg, alt AMSL mm.
        The mock's telemetry puts local (0, 0, home z) at the configured home lat / lon."""
        c = self.config
        return (int(round(c.home_lat * 1e7)), int(round(c.home_lon * 1e7)),
                int(round((c.home_alt + self.home[2]) * 1000)))

    def _parse_setpoint(self, m) -> tuple[Optional[Setpoint], str, str, str]:
        """-> (Setpoint in local NED, kind, reason, outcome).  outcome: "ok"; "stop"
        (ArduPilot's init(true)); "keep" (the previous setpoint stays); "text:..." (PX4:
        dropped with that critical STATUSTEXT)."""
        mask = m.type_mask
        frame = m.coordinate_frame
        is_global = m.get_msgId() == MSG_SETPOINT_GLOBAL
        is_ap = isinstance(self.face, ArduPilotFace)
        acc_on = not mask & ACC_BITS if is_ap else (mask & ACC_BITS == 0)
        if is_ap:
            return self._parse_ardupilot(m, mask, frame, is_global)
        return self._parse_px4(m, mask, frame, is_global, acc_on)

    def _parse_ardupilot(self, m, mask: int, frame: int, is_global: bool):
        """ArduCopter/GCS_Mavlink.cpp handle_message_set_position_target_local_ned / _global_int;
        the type_mask rule is arducopter.guided_submode."""
        pos_on, vel_on, acc_on = (not mask & POS_BITS), (not mask & VEL_BITS), (not mask & ACC_BITS)
        if mask & FORCE_BIT and acc_on:
            return None, "", "force inputs are not supported", "stop"
        if not is_global and frame not in LOCAL_FRAMES:
            return None, "", f"unsupported frame {frame}", "stop"
        sub = guided_submode(mask)
        if sub is None:
            return None, "", f"type_mask {mask:#x}: no GUIDED sub-mode", "stop"
        yaw_now = self.yaw
        body = not is_global and frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
        c, s_ = math.cos(yaw_now), math.sin(yaw_now)

        def rot(vec):  # copter.rotate_body_frame_to_NE
            return None if vec is None else (c * vec[0] - s_ * vec[1], s_ * vec[0] + c * vec[1], vec[2])

        pos = vel = acc = None
        if pos_on:
            if is_global:
                pos, why = self._global_to_local_ap(m, frame, sub)
                if pos is None:
                    return None, "", why, "keep" if why.startswith("terrain") and sub == "Pos" else "stop"
            else:
                pos = (m.x, m.y, m.z)
                if body:
                    pos = rot(pos)
                if frame != FRAME_LOCAL_NED:
                    p = self.plant.state.position
                    pos = (p[0] + pos[0], p[1] + pos[1], p[2] + pos[2])
        if vel_on:
            vel = (m.vx, m.vy, m.vz)
            vel = rot(vel) if body else vel
        if acc_on:
            acc = (m.afx, m.afy, m.afz)
            acc = rot(acc) if body else acc
        if is_global and sub == "PosVelAccel":
            acc = None  # set_pos_vel_NEU_m: a GLOBAL_INT position + velocity drops the acceleration
        if sub == "Pos":
            vel = acc = None
        yaw = None
        if not m.type_mask & YAW_BIT and math.isfinite(m.yaw):
            yaw = yaw_now + m.yaw if body else m.yaw
        else:
            yaw = self.hold_yaw if self.hold_yaw is not None else yaw_now
        return self._checked(pos, vel, acc, yaw, "stop")

    def _global_to_local_ap(self, m, frame: int, sub: str):
        """Location from the message (GCS_Mavlink.cpp), then get_vector_from_origin_NEU."""
        if not check_latlng(m.lat_int, m.lon_int):
            return None, "latitude / longitude out of range"
        if frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT):
            above_home = False
        elif frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            above_home = True
        elif frame in (M.MAV_FRAME_GLOBAL_TERRAIN_ALT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
            # posvel: "posvel controller does not support alt-above-terrain"; a goto needs
            # terrain data, which the mock has none of: set_destination fails, target kept
            return None, "terrain altitude: no terrain data" if sub == "Pos" else "posvel above terrain"
        else:
            return None, f"unknown coordinate frame {frame}"
        o_lat, o_lng, o_alt_mm = self.origin_latlon()
        alt_cm = int(np.float32(m.alt) * np.float32(100.0))  # int32_t(packet.alt*100)
        if above_home:
            alt_cm += int(round(self.config.home_alt * 100))  # + home.alt
        alt_above_origin_cm = alt_cm - int(round(o_alt_mm / 10))
        n, e = ardupilot_vector_from_origin_ne(o_lat, o_lng, m.lat_int, m.lon_int)
        return (n, e, -alt_above_origin_cm * 0.01), ""

    def _parse_px4(self, m, mask: int, frame: int, is_global: bool, acc_on: bool):
        """PX4 mavlink_receiver.cpp handle_message_set_position_target_local_ned / _global_int.
        Per-axis masks (PX4 passes single NaN axes on) are not modelled: rejected."""
        name = "SET_POSITION_TARGET_GLOBAL_INT" if is_global else "SET_POSITION_TARGET_LOCAL_NED"

        def group(bits):
            b = mask & bits
            return True if b == 0 else (False if b == bits else None)

        pos_on, vel_on = group(POS_BITS), group(VEL_BITS)
        acc_on = group(ACC_BITS)
        if is_global and pos_on is None:
            pos_on = False  # any position bit: x, y, z all NaN
        if None in (pos_on, vel_on, acc_on):
            return None, "", "per-axis type_mask not supported", "keep"
        pos = vel = acc = None
        R = None
        if not is_global:
            if frame == FRAME_BODY_NED:
                pos_on = False  # position NaN; velocity and acceleration rotated by the attitude
                R = _dcm(*self.plant.state.attitude)
            elif frame != FRAME_LOCAL_NED:
                return None, "", f"frame {frame} unsupported", f"text:{name} coordinate frame {frame} unsupported"
            if pos_on:
                pos = (m.x, m.y, m.z)
        elif pos_on:
            o_lat, o_lng, o_alt_mm = self.origin_latlon()
            ref_alt = o_alt_mm / 1000.0
            x, y = px4_project(o_lat * 1e-7, o_lng * 1e-7, m.lat_int / 1e7, m.lon_int / 1e7)
            alt = float(np.float32(m.alt))
            if frame == M.MAV_FRAME_GLOBAL_INT:
                z = ref_alt - alt
            elif frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
                z = (self.config.home_alt - alt) - ref_alt  # as mavlink_receiver.cpp writes it
            elif frame == M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT:
                return None, "", "no valid terrain altitude", "keep"  # returns silently
            else:
                return None, "", f"invalid coordinate frame {frame}", f"text:{name} invalid coordinate frame {frame}"
            pos = (x, y, float(np.float32(z)))
        if vel_on:
            vel = (m.vx, m.vy, m.vz)
        if acc_on:
            acc = (m.afx, m.afy, m.afz)
        if R is not None:
            vel = None if vel is None else tuple(float(c) for c in R @ np.array(vel))
            acc = None if acc is None else tuple(float(c) for c in R @ np.array(acc))
        if acc is not None and mask & FORCE_BIT:
            return None, "", "force not supported", "text:SET_POSITION_TARGET_LOCAL_NED force not supported"
        if pos is None and vel is None and acc is None:
            return None, "", "no field present", ("keep" if is_global else f"text:{name} invalid")
        yaw = m.yaw if not mask & YAW_BIT and math.isfinite(m.yaw) else (
            self.hold_yaw if self.hold_yaw is not None else self.yaw)
        return self._checked(pos, vel, acc, yaw, "keep")

    def _checked(self, pos, vel, acc, yaw, fail: str):
        for vec, limit in ((pos, SANE_POSITION), (vel, SANE_VELOCITY), (acc, SANE_ACCEL)):
            if vec is not None and not all(math.isfinite(c) for c in vec):
                return None, "", "non-finite value", fail
            if vec is not None and max(abs(c) for c in vec) > limit:
                return None, "", "value out of range", fail
        kind = ("pos" if pos is not None else "") + ("vel" if vel is not None else "") + \
            ("acc" if acc is not None else "")
        kind = {"pos": "pos", "posvel": "posvel", "posvelacc": "posvel", "posacc": "posvel",
                "vel": "vel", "velacc": "vel", "acc": "acc"}[kind]
        try:
            return Setpoint(pos, vel, acc, yaw), kind, "", "ok"
        except ValueError as exc:
            return None, "", str(exc), fail

    # commands ---------------------------------------------------------------------------
    def _ack(self, m, command: int, result: int) -> None:
        self._send(self.encoder.mav.command_ack_encode(command, result, 0, 0, m.get_srcSystem(),
                                                       m.get_srcComponent()))

    def _on_command(self, m, cmd: int, p: tuple, is_int: bool) -> None:
        self.counters["commands"] += 1
        try:
            res = self._command(m, cmd, p)
        except (ValueError, OverflowError):
            res = M.MAV_RESULT_DENIED
        if res is None:
            res = M.MAV_RESULT_UNSUPPORTED
        if res == M.MAV_RESULT_UNSUPPORTED:
            self.counters["commands_unsupported"] += 1
        self._ack(m, cmd, res)

    def _command(self, m, cmd: int, p: tuple) -> Optional[int]:
        nan = math.isnan
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if nan(p[0]):
                return M.MAV_RESULT_DENIED
            if p[0] >= 0.5:
                return self.arm()
            return self.disarm(force=(not nan(p[1]) and int(p[1]) == FORCE_MAGIC))
        if cmd == M.MAV_CMD_DO_SET_MODE:
            if nan(p[0]) or not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return M.MAV_RESULT_UNSUPPORTED
            main = 0 if nan(p[1]) else int(p[1])
            sub = 0 if nan(p[2]) else int(p[2])
            if isinstance(self.face, Px4Face):
                return self.request_mode(self.face.mode_from_custom(main, sub))
            return self.request_mode(self.face.mode_from_custom(main))
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6])
        if cmd == M.MAV_CMD_NAV_LAND:
            return self.request_mode("land")
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.request_mode("rtl")
        if cmd == M.MAV_CMD_NAV_LOITER_UNLIM and isinstance(self.face, Px4Face):
            return self.request_mode("hold")
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            if nan(p[0]) or nan(p[1]):
                return M.MAV_RESULT_DENIED
            return self._set_message_interval(p[0], p[1])
        if cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            if nan(p[0]):
                return M.MAV_RESULT_DENIED
            mid = int(p[0])
            iv = self.stream_interval_us(mid) if mid in STREAMABLE else 0
            self._send(self.encoder.mav.message_interval_encode(mid, iv))
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            if nan(p[0]):
                return M.MAV_RESULT_DENIED
            if int(p[0]) == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:  # ArduPilot MSG_ORIGIN, PX4's stream
                lat, lon, alt = self.origin_latlon()
                self._send(self.encoder.mav.gps_global_origin_encode(lat, lon, alt, self.t_us))
                return M.MAV_RESULT_ACCEPTED
            msg = self._build(int(p[0]))
            if msg is None:
                return M.MAV_RESULT_UNSUPPORTED
            self._send(msg)
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send(self._build(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_GET_HOME_POSITION:
            self._send(self._build(M.MAVLINK_MSG_ID_HOME_POSITION))
            return M.MAV_RESULT_ACCEPTED
        return None

    # stream rates -------------------------------------------------------------------------
    # Both autopilots keep one interval per message and let the last request win: a
    # SET_MESSAGE_INTERVAL replaces the message's interval, and on ArduPilot a
    # REQUEST_DATA_STREAM re-initialises the interval of every message of its group
    # (so it replaces an earlier SET_MESSAGE_INTERVAL of those messages, and the other way round).
    def _on_request_data_stream(self, m) -> None:
        """ArduPilot GCS_Common.cpp GCS_MAVLINK::handle_request_data_stream: start_stop 0 stops,
        1 starts at req_message_rate, anything else is ignored; MAV_DATA_STREAM_ALL sets every
        stream but PARAMS; each stream's rate goes to its SRx_ parameter (streamRates[], set,
        not saved) and initialise_message_intervals_for_stream sets the interval of each of its
        messages to get_interval_for_stream (1000 / rate ms, integer: faces.group_rates)."""
        if m.start_stop == 0:
            rate = 0
        elif m.start_stop == 1:
            rate = m.req_message_rate
        else:
            return
        groups = self.face.group_for_stream_id(m.req_stream_id)
        for g in groups:
            self.params.set(f"SR0_{g}", rate)
            for mid in self.face.GROUPS[g][1]:
                self._interval_override.pop(mid, None)  # set_ap_message_interval replaces it
        if groups:
            self.update_stream_rates()

    def _set_message_interval(self, p1: float, p2: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL, each autopilot's way."""
        if isinstance(self.face, ArduPilotFace):
            # GCS_Common.cpp GCS_MAVLINK::set_message_interval((uint32_t)param1, (int32_t)param2):
            # 0 the default (the message's stream rate), -1 stop, below 1000 us 1 ms, above 60 s
            # 60 s, else interval_us / 1000 ms (integer); FAILED for a message it cannot send
            mid, iv = int(p1), int(p2)
            if mid not in STREAMABLE:
                return M.MAV_RESULT_FAILED
            if iv == 0:
                if not any(mid in msgs for _sid, msgs in self.face.GROUPS.values()):
                    return M.MAV_RESULT_FAILED  # get_default_interval_for_mavlink_message_id
                self._interval_override.pop(mid, None)
            elif iv == -1:
                self._interval_override[mid] = 0
            else:
                ms = 1 if iv < 1000 else 60000 if iv > 60_000_000 else iv // 1000
                self._interval_override[mid] = ms * 1000
        else:
            # PX4 mavlink_receiver.cpp MavlinkReceiver::set_message_interval (roundf(param1)):
            # HEARTBEAT and a message without a stream FAILED; interval < 0 stops the stream,
            # > 0 sets rate 1e6 / interval, 0 the default rate of the link's mode
            mid, iv = int(round(p1)), float(p2)
            if mid == M.MAVLINK_MSG_ID_HEARTBEAT or mid not in STREAMABLE:
                return M.MAV_RESULT_FAILED
            if iv < -0.00001:
                self._interval_override[mid] = 0
            elif iv > 0.00001:
                self._interval_override[mid] = int(iv)
            else:
                self._interval_override.pop(mid, None)
        self.update_stream_rates()
        return M.MAV_RESULT_ACCEPTED

    def _takeoff(self, alt: float) -> int:
        if not self.armed:
            self.statustext("Takeoff denied: disarmed", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_DENIED if isinstance(self.face, Px4Face) else M.MAV_RESULT_FAILED
        s = self.true_state
        p = s.position
        if isinstance(self.face, Px4Face):
            # param7: AMSL altitude; NaN (or not above home): MIS_TAKEOFF_ALT above home
            if math.isnan(alt) or alt <= self.config.home_alt:
                z = self.home[2] - self.params.get("MIS_TAKEOFF_ALT")
            else:
                z = self.home[2] - (alt - self.config.home_alt)
            self.takeoff_goal = (p[0], p[1], min(z, p[2]))
            self._enter_mode("takeoff")
            return M.MAV_RESULT_ACCEPTED
        # ArduCopter: GUIDED only, param7 metres above home, only from the ground
        # (ArduCopter/takeoff.cpp Mode::do_user_takeoff: armed, ap.land_complete,
        # has_user_takeoff; GCS_Mavlink.cpp handle_MAV_CMD_NAV_TAKEOFF: FAILED otherwise)
        if self.mode != "guided":
            return M.MAV_RESULT_FAILED
        if not self.on_ground:
            return M.MAV_RESULT_FAILED
        if math.isnan(alt) or alt <= 0:
            alt = self.params.get("PILOT_TKOFF_ALT") / 100.0 or 2.5
        goal = (p[0], p[1], self.home[2] - alt)
        self.hold_yaw = s.attitude[2]  # ModeGuided::do_user_takeoff_start: auto_yaw HOLD
        if self.controller is None:
            # the paper's controller: a climb profile at WPNAV_SPEED_UP, its demand at rest lifts it
            self.ramp = Ramp(p, goal, self.face.takeoff_speed(), self.t)
            return M.MAV_RESULT_ACCEPTED
        # The stock ArduCopter controller.  ModeGuided::do_user_takeoff_start (mode_guided.cpp)
        # sets SubMode::TakeOff, pos_control->init_z_controller() and auto_takeoff.start(alt);
        # ModeGuided::takeoff_run -> _AutoTakeoff::run (takeoff.cpp) then climbs with
        # pos_control->input_pos_vel_accel_z(complete_alt, 0, 0), the horizontal velocity
        # held at zero, and the vehicle's own shaping limits (WPNAV_SPEED_UP, WPNAV_ACCEL_Z).
        # Here: a position target straight above, the controller's Pos sub-mode (input_pos_xyz
        # with a vertical direction: the same limits, the horizontal position held).
        self.ramp = None
        self.external = Setpoint(goal, yaw=self.hold_yaw)
        self.external_kind = "pos"
        self.last_external_t = self.t
        # _AutoTakeoff::run keeps ap.land_complete only while the motors spool up and the
        # throttle slews up (TKOFF_SLEW_TIME); it clears it once the vehicle moves up
        # (accel >= 50 % of the maximum, climb >= 10 % of WPNAV_SPEED_UP, or throttle >= 90 %).
        # The mock models neither spool states nor the throttle slew on the ground, and its
        # lift-off rule (the controller's demand at rest, one step from a reset) never sees the
        # shaped climb start (one jerk-limited step from rest asks for PSC_JERK_Z x dt = 1 cm/s^2):
        # without this the vehicle sat armed on the ground until DISARM_DELAY.  So the takeoff
        # clears it: the body leaves the ground now, the controller initialised at rest on the
        # hover throttle (init_z_controller), and climbs on its shaped path.
        self._lift_off()
        return M.MAV_RESULT_ACCEPTED

    def _set_mode(self, base_mode: int, custom_mode: int) -> int:
        if not base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED
        if isinstance(self.face, Px4Face):
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
            return self.request_mode(self.face.mode_from_custom(main, sub))
        return self.request_mode(self.face.mode_from_custom(custom_mode))

    # parameters -------------------------------------------------------------------------
    def _send_param(self, p: Param) -> None:
        self._send(self.encoder.mav.param_value_encode(p.name.encode(), self.params.encode(p), p.type,
                                                       len(self.params), self.params.index(p.name)))
