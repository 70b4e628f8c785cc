"""ArduCopter's type_mask rule: which fields of a SET_POSITION_TARGET_LOCAL_NED select
which ModeGuided sub-mode (ArduCopter/GCS_Mavlink.cpp
``handle_message_set_position_target_local_ned``; docs/mock_arducopter.md, section 1).
The controller (copter.py) flies by it, and the vehicle's face answers by it
(commands.py, telemetry.py).

This module never imports mavguard nor pymavlink.
"""

from __future__ import annotations

from typing import Optional


# SET_POSITION_TARGET_LOCAL_NED type_mask bits (MAVLink POSITION_TARGET_TYPEMASK), as
# GCS_Mavlink.cpp names them: MAVLINK_SET_POS_TYPE_MASK_{POS,VEL,ACC}_IGNORE are the
# three bits of a group, FORCE_SET bit 9.  (The values are MAVLink's; written here because
# this module must not import pymavlink.)
MASK_POS_IGNORE = 0x007
MASK_VEL_IGNORE = 0x038
MASK_ACC_IGNORE = 0x1C0
MASK_FORCE_SET = 0x200

# The guided sub-modes (ModeGuided::SubMode) and the ModeGuided call that selects each.
SUBMODE_CALLS = {
    "Pos": "set_destination",
    "VelAccel": "set_velaccel",  # set_velocity is set_velaccel with zero acceleration
    "Accel": "set_accel",
    "PosVelAccel": "set_destination_posvelaccel",
}


def guided_submode(type_mask: int) -> Optional[str]:
    """The ModeGuided sub-mode a SET_POSITION_TARGET_LOCAL_NED type_mask selects, or None.

    ArduCopter/GCS_Mavlink.cpp, ``handle_message_set_position_target_local_ned``: a group
    is ignored when *any* of its three bits is set (``type_mask & ..._POS_IGNORE``), and

      force set with acceleration present       -> rejected ("Force inputs are not supported")
      position and velocity present             -> set_destination_posvelaccel ("PosVelAccel";
                                                   acceleration used if present, else zero)
      position ignored, velocity present        -> set_velaccel ("VelAccel")
      position, velocity ignored, accel present -> set_accel ("Accel")
      position present, velocity, accel ignored -> set_destination ("Pos")
      anything else (pos + acc, nothing)        -> rejected

    A rejection is ``copter.mode_guided.init(true)``: "input is not valid so stop"
    (VelAccel with zero targets).  None here means that.  Frames and non-finite values
    are the face's business; this is the type_mask rule alone.
    """
    m = int(type_mask)
    pos_ignore = bool(m & MASK_POS_IGNORE)
    vel_ignore = bool(m & MASK_VEL_IGNORE)
    acc_ignore = bool(m & MASK_ACC_IGNORE)
    if (m & MASK_FORCE_SET) and not acc_ignore:
        return None
    if not pos_ignore and not vel_ignore:
        return "PosVelAccel"
    if pos_ignore and not vel_ignore:
        return "VelAccel"
    if pos_ignore and vel_ignore and not acc_ignore:
        return "Accel"
    if not pos_ignore and vel_ignore and acc_ignore:
        return "Pos"
    return None


def setpoint_submode(sp) -> Optional[str]:
    """The same rule for a ``dynamics.Setpoint`` (None fields are ignored groups)."""
    p, v, a = sp.position is not None, sp.velocity is not None, sp.acceleration is not None
    if p and v:
        return "PosVelAccel"
    if v:
        return "VelAccel"
    if a and not p:
        return "Accel"
    if p:
        return None if a else "Pos"
    return None
