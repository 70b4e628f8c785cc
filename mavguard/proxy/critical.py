"""What a peer other than the trusted GCS may never send (``SAFETY_CRITICAL``), and what
a dropped frame asked for, in a few words (the alerts' and the ledger's keys)."""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import ardupilotmega as _M

from mavguard.protocol.frames import Frame

from .envelope import MSG_LOCAL_NED

__all__ = ["CRITICAL_NAMES", "SAFETY_CRITICAL", "message_name", "critical_kind", "command_detail",
           "frame_detail"]

# What a peer other than the trusted GCS may never send to the vehicle: whatever flies
# it, changes how it flies, what it believes or what it will do (ids from pymavlink's
# dialect).  The brief's list first, then what equally moves or reconfigures a vehicle.
CRITICAL_NAMES = (
    "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET",
    "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET", "PARAM_EXT_SET",
    "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
    "MISSION_WRITE_PARTIAL_LIST", "SETUP_SIGNING", "FILE_TRANSFER_PROTOCOL",
    "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE", "SET_ACTUATOR_CONTROL_TARGET", "SET_GPS_GLOBAL_ORIGIN",
    "SET_HOME_POSITION", "GPS_INJECT_DATA", "GPS_RTCM_DATA", "LOG_ERASE", "FENCE_POINT", "RALLY_POINT",
)
SAFETY_CRITICAL: dict = {getattr(_M, "MAVLINK_MSG_ID_" + n): n for n in CRITICAL_NAMES
                         if hasattr(_M, "MAVLINK_MSG_ID_" + n)}
_COMMAND_IDS = frozenset((_M.MAVLINK_MSG_ID_COMMAND_LONG, _M.MAVLINK_MSG_ID_COMMAND_INT))
_CMD = struct.Struct("<7fH")  # COMMAND_LONG and COMMAND_INT: 28 bytes of params, then the command


def message_name(msgid: int) -> str:
    cls = _M.mavlink_map.get(msgid)
    return cls.msgname if cls is not None else f"msgid {msgid}"


def critical_kind(frame: Frame) -> str:
    """The alert key of a safety-critical frame: its message, and a command's MAV_CMD."""
    name = SAFETY_CRITICAL[frame.msgid]
    if frame.msgid in _COMMAND_IDS:
        p = frame.payload
        cmd = (p[28] | p[29] << 8) if len(p) >= 30 else (p[28] if len(p) == 29 else 0)
        entry = _M.enums["MAV_CMD"].get(cmd)
        return f"{name} {entry.name if entry is not None else cmd}"
    return name


def command_detail(frame: Frame) -> str:
    """``MAV_CMD_COMPONENT_ARM_DISARM (400) p1=0 p2=21196`` for a COMMAND_LONG / _INT."""
    p = frame.payload
    p = p + bytes(max(0, _CMD.size - len(p)))
    vals = _CMD.unpack(p[:_CMD.size])
    cmd = vals[7]
    entry = _M.enums.get("MAV_CMD", {}).get(cmd)
    name = entry.name if entry is not None else "MAV_CMD"
    extra = ""
    if cmd == _M.MAV_CMD_COMPONENT_ARM_DISARM:
        extra = (" disarm" if vals[0] == 0 else " arm") + (", forced" if vals[1] in (21196, 2989) else "")
    return f"{name} ({cmd}) p1={vals[0]:g} p2={vals[1]:g}{extra}"


def frame_detail(frame: Frame) -> str:
    """What a dropped frame asked for, in a few words (off the hot path)."""
    mid = frame.msgid
    name = message_name(mid)
    try:
        if mid in _COMMAND_IDS:
            return f"{name} {command_detail(frame)}"
        if mid == _M.MAVLINK_MSG_ID_PARAM_SET:
            pid = frame.payload[6:22].split(b"\0", 1)[0].decode("ascii", "replace")
            return f"{name} {pid}"
        if mid == _M.MAVLINK_MSG_ID_SET_MODE:
            p = frame.payload + bytes(6)
            custom, _, base = struct.unpack("<IBB", p[:6])
            return f"{name} base_mode {base} custom_mode {custom}"
        if mid == MSG_LOCAL_NED:
            from .envelope import local_ned_fields

            f = local_ned_fields(frame)
            return f"{name} ({f[1]:.6g}, {f[2]:.6g}, {f[3]:.6g}) frame {f[15]} mask {f[12]}"
    except (struct.error, ValueError, IndexError):
        pass
    return name
