"""The autopilots' rules, as the guard models them: which setpoints they follow, and how.

``interpret_setpoint`` gives the reference a vehicle takes from a
SET_POSITION_TARGET_LOCAL_NED:

* PX4 offboard: a group (position / velocity / acceleration) is used when none of
  its three ignore bits is set; a partly masked group, a force setpoint, a setpoint
  with no group, or a non-finite value is rejected and the vehicle keeps the previous
  setpoint.
* ArduPilot GUIDED: a group counts as absent if any of its bits is set; the accepted
  combinations are pos, pos+vel, pos+vel+acc, vel, vel+acc, acc; anything else makes
  the vehicle stop (hold where it is), which the guard cannot model: the reference
  becomes unknown and the estimator pauses.
* Only MAV_FRAME_LOCAL_NED carries an absolute desired trajectory.  Offset and body
  frames are relative to where the vehicle is when it receives them; the guard does
  not guess that moment, so such a setpoint makes the reference unknown too.

``following_setpoints`` says whether the vehicle tracks setpoints at all (the
estimator runs only then, since its model is "the vehicle tracks the setpoint"):
PX4 OFFBOARD (custom main mode 6), ArduCopter GUIDED (4), ArduPlane / Rover GUIDED
(15); armed.  A vehicle whose HEARTBEAT was not seen yet, or whose autopilot is
neither, is assumed to follow.

The type_mask bits are ``protocol.setpoint``'s; the MAV_AUTOPILOT / MAV_TYPE values
are common.xml's.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from mavguard.estimation.model import Reference
from mavguard.protocol.messages import SetPositionTargetLocalNed
from mavguard.protocol.setpoint import (
    ACCELERATION_IGNORE,
    FORCE_SET,
    POSITION_IGNORE,
    VELOCITY_IGNORE,
    YAW_IGNORE,
    CoordinateFrame,
)

__all__ = [
    "AUTOPILOT_PX4", "AUTOPILOT_ARDUPILOT", "AUTOPILOT_INVALID", "MAV_TYPE_GCS",
    "MAV_MODE_FLAG_SAFETY_ARMED", "autopilot_name", "interpret_setpoint", "following_setpoints",
    "mode_name",
]

AUTOPILOT_ARDUPILOT = 3  # MAV_AUTOPILOT_ARDUPILOTMEGA
AUTOPILOT_INVALID = 8  # MAV_AUTOPILOT_INVALID: not a flight controller (a GCS, a companion)
AUTOPILOT_PX4 = 12
MAV_TYPE_GCS = 6
MAV_MODE_FLAG_SAFETY_ARMED = 0x80
PX4_MAIN_OFFBOARD = 6
COPTER_TYPES = frozenset((2, 3, 4, 13, 14, 15, 21, 29, 35))  # quad, coax, heli, hexa, octo, tri, dodeca, decarotor...
ARDUCOPTER_GUIDED = 4
ARDU_OTHER_GUIDED = 15  # ArduPlane, Rover

_GROUPS = (POSITION_IGNORE, VELOCITY_IGNORE, ACCELERATION_IGNORE)
#: the groups GUIDED accepts (has position, velocity, acceleration)
_GUIDED_OK = frozenset(((1, 0, 0), (1, 1, 0), (1, 1, 1), (0, 1, 0), (0, 1, 1), (0, 0, 1)))

PX4_MAIN_MODES = {1: "manual", 2: "altctl", 3: "posctl", 4: "auto", 5: "acro", 6: "offboard",
                  7: "stabilized", 8: "rattitude", 9: "termination"}
PX4_AUTO_SUBMODES = {1: "ready", 2: "takeoff", 3: "loiter", 4: "mission", 5: "rtl", 6: "land", 8: "follow"}
COPTER_MODES = {0: "stabilize", 1: "acro", 2: "alt_hold", 3: "auto", 4: "guided", 5: "loiter", 6: "rtl",
                7: "circle", 9: "land", 16: "poshold", 17: "brake", 20: "guided_nogps"}


def autopilot_name(autopilot: Optional[int]) -> str:
    return {AUTOPILOT_PX4: "px4", AUTOPILOT_ARDUPILOT: "ardupilot", None: "unknown"}.get(autopilot, "other")


def mode_name(autopilot: Optional[int], mav_type: Optional[int], custom_mode: Optional[int]) -> str:
    if custom_mode is None:
        return "unknown"
    if autopilot == AUTOPILOT_PX4:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = PX4_MAIN_MODES.get(main, f"px4:{custom_mode:#x}")
        return f"{name}.{PX4_AUTO_SUBMODES.get(sub, sub)}" if main == 4 else name
    if autopilot == AUTOPILOT_ARDUPILOT:
        if mav_type in COPTER_TYPES:
            return COPTER_MODES.get(custom_mode, f"mode {custom_mode}")
        return "guided" if custom_mode == ARDU_OTHER_GUIDED else f"mode {custom_mode}"
    return f"mode {custom_mode}"


def following_setpoints(autopilot: Optional[int], mav_type: Optional[int], base_mode: Optional[int],
                        custom_mode: Optional[int]) -> bool:
    """Does a vehicle in this HEARTBEAT state track external position setpoints?"""
    if autopilot is None or base_mode is None:
        return True  # nothing known yet: assume it does (the estimator's warm-up covers the start)
    if not base_mode & MAV_MODE_FLAG_SAFETY_ARMED:
        return False
    if autopilot == AUTOPILOT_PX4:
        return (custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD
    if autopilot == AUTOPILOT_ARDUPILOT:
        if mav_type in COPTER_TYPES:
            return custom_mode == ARDUCOPTER_GUIDED
        return custom_mode == ARDU_OTHER_GUIDED
    return True


def _groups(autopilot: Optional[int], frame: int, m: int) -> tuple:
    """(has position, has velocity, has acceleration) that the autopilot takes from a
    setpoint of this frame and type_mask, or (None, why) when it takes none."""
    if frame != CoordinateFrame.LOCAL_NED:
        return None, f"frame {frame} is not MAV_FRAME_LOCAL_NED"
    if autopilot == AUTOPILOT_ARDUPILOT:
        has = tuple(not m & bits for bits in _GROUPS)
        if has[2] and m & FORCE_SET:
            return None, "force setpoint"
        if tuple(int(h) for h in has) not in _GUIDED_OK:
            return None, f"type_mask {m:#x}: not a combination GUIDED accepts (the vehicle stops)"
        return has, "ok"
    groups = [m & bits for bits in _GROUPS]
    if any(g not in (0, bits) for g, bits in zip(groups, _GROUPS)):
        return None, f"type_mask {m:#x}: a partly masked group (rejected)"
    has = tuple(g == 0 for g in groups)
    if has[2] and m & FORCE_SET:
        return None, "force setpoint (rejected)"
    if not any(has):
        return None, f"type_mask {m:#x}: no field (rejected)"
    return has, "ok"


_KINDS: dict = {}  # (autopilot, frame, type_mask) -> _groups(...): a GCS uses a handful


def interpret_setpoint(sp: SetPositionTargetLocalNed, autopilot: Optional[int]) -> tuple[Optional[Reference], str]:
    """The reference a vehicle of this autopilot family takes from ``sp``.

    Returns (Reference, "ok"), or (None, why) when the vehicle rejects it (PX4: keeps
    the previous setpoint; ``why`` ends in "(rejected)") or does something the guard
    cannot model (ArduPilot stop, relative frames).  See the module docstring.
    """
    key = (autopilot, sp.coordinate_frame, sp.type_mask)
    kind = _KINDS.get(key)
    if kind is None:
        kind = _KINDS[key] = _groups(*key)
    has, why = kind
    if has is None:
        return None, why
    p = v = a = None
    if has[0]:
        if not math.isfinite(sp.x + sp.y + sp.z):
            return None, "non-finite position"
        p = np.array((sp.x, sp.y, sp.z))
    if has[1]:
        if not math.isfinite(sp.vx + sp.vy + sp.vz):
            return None, "non-finite velocity"
        v = np.array((sp.vx, sp.vy, sp.vz))
    if has[2]:
        if not math.isfinite(sp.afx + sp.afy + sp.afz):
            return None, "non-finite acceleration"
        a = np.array((sp.afx, sp.afy, sp.afz))
    yaw = None if sp.type_mask & YAW_IGNORE or not math.isfinite(sp.yaw) else float(sp.yaw)
    return Reference.trusted(p, v, a, yaw), "ok"  # checked above: finite float 3-arrays
