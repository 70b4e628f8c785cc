"""The autopilot faces: what differs between PX4 and ArduPilot on the wire.

The HEARTBEAT identity and mode numbering, parameter names and encoding, the telemetry
stream configuration, the version and capabilities a client reads.  The rules a face
applies to setpoints and commands are in ``commands`` and ``vehicle``, which ask
``isinstance(vehicle.face, ...)``; ``docs/sitl_mock.md`` lists what each face models.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Optional

from pymavlink.dialects.v20 import ardupilotmega as M

from .dynamics import Params, Vec3
from .params import INT8, INT16, INT32, REAL32, ParamTable


class Face(ABC):
    """What differs between autopilots.  Behaviours: hold, external, takeoff, land, rtl."""

    name = "generic"
    mav_autopilot = M.MAV_AUTOPILOT_GENERIC
    bytewise_params = True
    default_streams: dict[int, float] = {}

    def __init__(self, vehicle):
        self.v = vehicle  # the vehicle.Vehicle it is the face of (not imported: vehicle imports faces)

    # modes ------------------------------------------------------------------------------
    def mode_names(self) -> list[str]:
        return list(self.MODES)

    @abstractmethod
    def custom_mode(self, mode: str) -> int:
        """HEARTBEAT custom_mode of ``mode``."""

    def behaviour(self, mode: str) -> str:
        return self.MODES[mode][1]

    # the position controller's gains ----------------------------------------------------
    # Both autopilots cascade it, vel_sp = P_pos (p_sp - p) + v_ff, acc = P_vel (vel_sp - v) + a_ff;
    # their names for (P_pos xy, P_vel xy, P_pos z, P_vel z):
    GAIN_PARAMS: tuple[str, str, str, str]

    def add_gain_params(self, t: ParamTable, prm: Params) -> None:
        """The gains as the autopilot's parameters; setting one changes the controller at once."""
        v = self.v
        pos_xy, vel_xy, pos_z, vel_z = self.GAIN_PARAMS
        # Eq. 5 as the cascade: P_pos = kp / kv, P_vel = kv
        t.add(pos_xy, prm.kp[0] / prm.kv[0], REAL32, lambda _: v.update_gains())
        t.add(vel_xy, prm.kv[0], REAL32, lambda _: v.update_gains())
        t.add(pos_z, prm.kp[2] / prm.kv[2], REAL32, lambda _: v.update_gains())
        t.add(vel_z, prm.kv[2], REAL32, lambda _: v.update_gains())

    def add_controller_params(self, t: ParamTable) -> bool:
        """The stock flight controller's parameters (its ``PARAMS``: names, types, defaults).

        A PARAM_SET goes to ``controller.set_param`` at once, and the table then holds what
        the controller applies (it may clamp, as the firmware does).  False when the vehicle
        flies the paper's controller, which has no firmware parameters.
        """
        ctl = getattr(self.v, "controller", None)
        if ctl is None:
            return False
        for name, (_default, ptype, _doc) in ctl.PARAMS.items():
            def on_set(value, n=name):
                ctl.set_param(n, value)
                t.lookup(n).value = ctl.get_param(n)
            t.add(name, ctl.get_param(name), ptype, on_set)
        return True

    @staticmethod
    def add_missing(t: ParamTable, name: str, value: float, ptype: int = REAL32, on_set=None) -> None:
        """Add a face parameter unless the controller already serves it."""
        if name not in t:
            t.add(name, value, ptype, on_set)

    def gains(self, t: ParamTable) -> tuple[Vec3, Vec3]:
        """(kp, kv) of Eq. 5 from the parameters (x and y share the xy gains)."""
        pos_xy, vel_xy, pos_z, vel_z = self.GAIN_PARAMS
        kv_xy, kv_z = t.get(vel_xy), t.get(vel_z)
        # Eq. 5 from the cascade: kp = P_pos x P_vel, kv = P_vel
        kp_xy, kp_z = t.get(pos_xy) * kv_xy, t.get(pos_z) * kv_z
        return (kp_xy, kp_xy, kp_z), (kv_xy, kv_xy, kv_z)

    # AUTOPILOT_VERSION ------------------------------------------------------------------
    extra_capabilities = 0  # what this autopilot adds to the capabilities both declare

    def capabilities(self) -> int:
        return (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | self.extra_capabilities)


class Px4Face(Face):
    """PX4 v1.14-like: custom_mode = main << 16 | sub << 24, OFFBOARD, COM_OF_LOSS_T."""

    name = "px4"
    mav_autopilot = M.MAV_AUTOPILOT_PX4
    bytewise_params = True
    # (main, sub) -> behaviour.  Manual modes have no RC here: they hold position.
    MODES = {
        "manual": ((1, 0), "hold"),
        "altctl": ((2, 0), "hold"),
        "posctl": ((3, 0), "hold"),
        "hold": ((4, 3), "hold"),  # AUTO_LOITER
        "takeoff": ((4, 2), "takeoff"),
        "land": ((4, 6), "land"),
        "rtl": ((4, 5), "rtl"),
        "offboard": ((6, 0), "external"),
        "stabilized": ((7, 0), "hold"),
    }
    # PX4's "normal" MAVLink mode (a GCS link): LOCAL_POSITION_NED at only 1 Hz.
    default_streams = {
        M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
        M.MAVLINK_MSG_ID_ATTITUDE: 15.0,
        M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.0,
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
        M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 1.0,
        M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
        M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
        M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    }

    def initial_mode(self) -> str:
        return "hold"

    def custom_mode(self, mode: str) -> int:
        main, sub = self.MODES[mode][0]
        return (main << 16) | (sub << 24)

    def mode_from_custom(self, main: int, sub: int) -> Optional[str]:
        if main == 4 and sub in (0, 1):  # AUTO / AUTO_READY: treated as loiter
            return "hold"
        for name, ((mm, ss), _) in self.MODES.items():
            if mm == main and (main != 4 or ss == sub):
                return name
        return None  # e.g. AUTO_MISSION, ACRO: not modelled

    def base_mode_flags(self, mode: str) -> int:
        b = self.MODES[mode][1]
        if mode in ("manual", "stabilized", "altctl", "posctl"):
            return M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if b in ("hold", "takeoff", "land", "rtl", "external"):
            return M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        return 0

    GAIN_PARAMS = ("MPC_XY_P", "MPC_XY_VEL_P_ACC", "MPC_Z_P", "MPC_Z_VEL_P_ACC")

    def setup_params(self, t: ParamTable, prm: Params, sysid: int, compid: int) -> None:
        if not self.add_controller_params(t):
            # the paper's controller: its gains as MPC_* (Eq. 5 as the cascade)
            self.add_gain_params(t, prm)
            self.add_missing(t, "MPC_XY_VEL_MAX", 12.0)
            self.add_missing(t, "MPC_TILTMAX_AIR", math.degrees(prm.max_tilt) if prm.max_tilt else 45.0)
        self.add_missing(t, "MPC_TKO_SPEED", 1.5)
        self.add_missing(t, "MPC_LAND_SPEED", 0.7)
        self.add_missing(t, "MIS_TAKEOFF_ALT", 2.5)
        self.add_missing(t, "COM_OF_LOSS_T", 1.0)
        self.add_missing(t, "COM_OBL_RC_ACT", 0, INT32)
        self.add_missing(t, "COM_DISARM_LAND", 2.0)
        self.add_missing(t, "COM_DISARM_PRFLT", 10.0)
        self.add_missing(t, "RTL_RETURN_ALT", 60.0)
        self.add_missing(t, "NAV_DLL_ACT", 0, INT32)
        self.add_missing(t, "COM_RC_IN_MODE", 1, INT32)
        self.add_missing(t, "MAV_SYS_ID", sysid, INT32)
        self.add_missing(t, "MAV_COMP_ID", compid, INT32)
        # 4001: gz_x500 (the stock plant's airframe); 10016: the Iris of the paper plant
        self.add_missing(t, "SYS_AUTOSTART", 4001 if getattr(self.v, "controller", None) else 10016, INT32)
        self.add_missing(t, "SYS_HITL", 0, INT32)
        self.add_missing(t, "CAL_ACC0_ID", 1310988, INT32)
        self.add_missing(t, "CAL_GYRO0_ID", 1310988, INT32)
        self.add_missing(t, "CAL_MAG0_ID", 197388, INT32)

    def takeoff_speed(self) -> float:
        return self.v.params.get("MPC_TKO_SPEED")

    def land_speed(self) -> float:
        return self.v.params.get("MPC_LAND_SPEED")

    def flight_sw_version(self) -> int:
        return (1 << 24) | (14 << 16) | (0 << 8) | 255  # v1.14.0, official release

    extra_capabilities = M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE


class ArduPilotFace(Face):
    """ArduCopter 4.5-like: copter mode numbers, GUIDED, GUID_TIMEOUT, SRx streams."""

    name = "ardupilot"
    mav_autopilot = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    bytewise_params = False
    MODES = {
        "stabilize": (0, "hold"),
        "althold": (2, "hold"),
        "auto": (3, "hold"),
        "guided": (4, "external"),
        "loiter": (5, "hold"),
        "rtl": (6, "rtl"),
        "land": (9, "land"),
        "poshold": (16, "hold"),
        "brake": (17, "hold"),
    }
    # Stream groups (REQUEST_DATA_STREAM ids and SRx_ names) -> the messages the mock makes.
    # ArduCopter/GCS_Mavlink.cpp STREAM_EXTENDED_STATUS_msgs carries MSG_POSITION_TARGET_GLOBAL_INT;
    # POSITION_TARGET_LOCAL_NED is in no group: only a SET_MESSAGE_INTERVAL (or REQUEST_MESSAGE) gets it.
    GROUPS = {
        "RAW_SENS": (M.MAV_DATA_STREAM_RAW_SENSORS, ()),
        "EXT_STAT": (M.MAV_DATA_STREAM_EXTENDED_STATUS,
                     (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                      M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT)),
        "RC_CHAN": (M.MAV_DATA_STREAM_RC_CHANNELS, ()),
        "RAW_CTRL": (M.MAV_DATA_STREAM_RAW_CONTROLLER, ()),
        "POSITION": (M.MAV_DATA_STREAM_POSITION,
                     (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)),
        "EXTRA1": (M.MAV_DATA_STREAM_EXTRA1, (M.MAVLINK_MSG_ID_ATTITUDE,)),
        "EXTRA2": (M.MAV_DATA_STREAM_EXTRA2, (M.MAVLINK_MSG_ID_VFR_HUD,)),
        "EXTRA3": (M.MAV_DATA_STREAM_EXTRA3, (M.MAVLINK_MSG_ID_SYSTEM_TIME,)),
        "PARAMS": (None, ()),
        "ADSB": (None, ()),
    }
    GROUP_DEFAULTS = {"RAW_SENS": 0, "EXT_STAT": 2, "RC_CHAN": 0, "RAW_CTRL": 0, "POSITION": 2,
                      "EXTRA1": 4, "EXTRA2": 4, "EXTRA3": 2, "PARAMS": 0, "ADSB": 0}

    def initial_mode(self) -> str:
        return "guided" if self.v.airborne_start else "stabilize"

    def custom_mode(self, mode: str) -> int:
        return self.MODES[mode][0]

    def mode_from_custom(self, number: int, _sub: int = 0) -> Optional[str]:
        for name, (n, _) in self.MODES.items():
            if n == number:
                return name
        return None

    def base_mode_flags(self, mode: str) -> int:
        flags = M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode in ("guided", "auto", "rtl", "land"):
            flags |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if mode == "auto":
            flags |= M.MAV_MODE_FLAG_AUTO_ENABLED
        if mode in ("stabilize", "althold", "loiter", "poshold"):
            flags |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        return flags

    GAIN_PARAMS = ("PSC_POSXY_P", "PSC_VELXY_P", "PSC_POSZ_P", "PSC_VELZ_P")

    def setup_params(self, t: ParamTable, prm: Params, sysid: int, compid: int) -> None:
        v = self.v
        stock = self.add_controller_params(t)
        if not stock:
            self.add_gain_params(t, prm)
        add = self.add_missing
        add(t, "GUID_TIMEOUT", 3.0)
        add(t, "WPNAV_SPEED_UP", 250.0)
        add(t, "WPNAV_SPEED_DN", 150.0)
        add(t, "LAND_SPEED", 50.0)
        add(t, "PILOT_TKOFF_ALT", 0.0)
        add(t, "RTL_ALT", 1500, INT32)
        add(t, "ANGLE_MAX", int(math.degrees(prm.max_tilt) * 100) if prm.max_tilt else 3000, INT16)
        self.add_missing(t, "DISARM_DELAY", 10, INT8)
        self.add_missing(t, "SYSID_THISMAV", sysid, INT16)
        self.add_missing(t, "SYSID_MYGCS", 255, INT16)
        self.add_missing(t, "FRAME_CLASS", 1, INT8)
        self.add_missing(t, "FRAME_TYPE", 1, INT8)
        for axis, val in zip("XYZ", (0.001, -0.002, 0.0015)):
            self.add_missing(t, f"INS_GYROFFS_{axis}", val)
            self.add_missing(t, f"INS_ACCOFFS_{axis}", val * 10)
        for axis, val in zip("XYZ", (12, -35, 40)):
            self.add_missing(t, f"COMPASS_OFS_{axis}", val)
        for port in range(3):
            for g in self.GROUPS:
                self.add_missing(t, f"SR{port}_{g}", self.GROUP_DEFAULTS[g], INT16,
                      (lambda _, p=port: v.update_stream_rates()) if port == 0 else None)

    def group_rates(self, t: ParamTable) -> dict[int, float]:
        """Message id -> Hz from the SR0_* parameters (the link is SERIAL0).

        As ArduPilot's GCS_Common.cpp GCS_MAVLINK::get_interval_for_stream: the interval is
        1000 / rate ms in integer arithmetic (3 Hz: 333 ms), 0 (not sent) for rate 0; the Hz
        returned is that interval's, so that the scheduler's 1e6 / Hz is the firmware's."""
        out = {}
        for g, (_, msgs) in self.GROUPS.items():
            rate = int(t.get(f"SR0_{g}"))
            ms = 1000 // rate if rate > 0 else 0
            hz = 1000.0 / ms if ms > 0 else 0.0
            for mid in msgs:
                out[mid] = max(out.get(mid, 0.0), hz)
        return out

    def group_for_stream_id(self, stream_id: int) -> list[str]:
        if stream_id == M.MAV_DATA_STREAM_ALL:
            return [g for g, (sid, _) in self.GROUPS.items() if sid is not None]
        return [g for g, (sid, _) in self.GROUPS.items() if sid == stream_id]

    def takeoff_speed(self) -> float:
        return self.v.params.get("WPNAV_SPEED_UP") / 100.0

    def land_speed(self) -> float:
        return self.v.params.get("LAND_SPEED") / 100.0

    def flight_sw_version(self) -> int:
        return (4 << 24) | (5 << 16) | (0 << 8) | 255  # 4.5.0, official

    extra_capabilities = M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION


FACES = {"px4": Px4Face, "ardupilot": ArduPilotFace}
