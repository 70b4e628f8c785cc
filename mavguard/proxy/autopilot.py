"""The autopilots' rules, as the guard models them: which setpoints they follow, and how.

``interpret_setpoint`` gives the reference a vehicle takes from a
SET_POSITION_TARGET_LOCAL_NED or SET_POSITION_TARGET_GLOBAL_INT (``interpret``: the
same with the ``Placement`` that writes a corrected reference back in the GCS's form).
The rules, with their sources (docs/proxy.md, "Setpoint forms"):

* PX4 offboard (mavlink_receiver.cpp ``handle_message_set_position_target_local_ned`` /
  ``_global_int``): a group (position / velocity / acceleration) is used when none of
  its three ignore bits is set; a partly masked group, a force setpoint, a setpoint
  with no group, or a non-finite value is rejected and the vehicle keeps the previous
  setpoint.  LOCAL_NED: MAV_FRAME_LOCAL_NED, and MAV_FRAME_BODY_NED for velocity and
  acceleration (rotated by the attitude; its position is ignored); any other frame is
  rejected.  GLOBAL_INT: GLOBAL_INT and GLOBAL_RELATIVE_ALT_INT positions are
  projected about the local reference; GLOBAL_TERRAIN_ALT_INT needs a terrain estimate;
  other frames are rejected when a position is given.
* ArduPilot GUIDED (ArduCopter/GCS_Mavlink.cpp): a group counts as absent if any of
  its bits is set; LOCAL_NED: pos, pos+vel(+acc), vel(+acc), acc in LOCAL_NED,
  LOCAL_OFFSET_NED (position relative to the vehicle), BODY_NED and BODY_OFFSET_NED
  (position, velocity, acceleration rotated by the yaw, position relative, yaw
  relative); GLOBAL_INT: pos (``set_destination``), pos+vel (the acceleration is not
  used), vel(+acc), acc, positions in GLOBAL(_INT), GLOBAL_RELATIVE_ALT(_INT) and, for
  position alone, GLOBAL_TERRAIN_ALT(_INT).  Anything else makes the vehicle stop
  (hold where it is), which the guard cannot model: the reference becomes unknown and
  the estimator pauses.
* Relative and global forms need the vehicle's pose and its geodetic origin at
  receipt (``SetpointContext``); without them the reference is unknown.  A
  terrain-relative altitude is the terrain's height plus ``alt``: the guard does not
  know the terrain's height, so such a target is recognised (its horizontal point is
  reported) but not modelled and never rewritten.

``following_setpoints`` says whether the vehicle tracks setpoints at all (the
estimator runs only then, since its model is "the vehicle tracks the setpoint"):
PX4 OFFBOARD (custom main mode 6), ArduCopter GUIDED (4), ArduPlane / Rover GUIDED
(15); armed.  A vehicle whose HEARTBEAT was not seen yet, or whose autopilot is
neither, is assumed to follow.  ``reference_holds``: an ArduPilot position target
(no velocity, no acceleration) is flown to and held however long no new one comes
(mode_guided.cpp has no timeout for it), so the guard keeps it fresh too.

The type_mask bits are ``protocol.setpoint``'s; the MAV_AUTOPILOT / MAV_TYPE values
are common.xml's.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from mavguard.estimation.model import Reference
from mavguard.protocol.globalpos import SetPositionTargetGlobalInt
from mavguard.protocol.messages import SetPositionTargetLocalNed
from mavguard.protocol.setpoint import (
    ACCELERATION_IGNORE,
    FORCE_SET,
    POSITION_IGNORE,
    VELOCITY_IGNORE,
    YAW_IGNORE,
    CoordinateFrame,
)

from . import geodesy
from .geodesy import ABSOLUTE_FRAMES, RELATIVE_FRAMES, TERRAIN_FRAMES, GlobalConversion, rotation

__all__ = [
    "AUTOPILOT_PX4", "AUTOPILOT_ARDUPILOT", "AUTOPILOT_INVALID", "MAV_TYPE_GCS",
    "MAV_MODE_FLAG_SAFETY_ARMED", "autopilot_name", "interpret_setpoint", "following_setpoints",
    "mode_name", "interpret", "Interpretation", "Placement", "SetpointContext", "reference_holds",
    "MSG_LOCAL", "MSG_GLOBAL",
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


MSG_LOCAL = SetPositionTargetLocalNed.MSG_ID  # 84
MSG_GLOBAL = SetPositionTargetGlobalInt.MSG_ID  # 86
FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED = CoordinateFrame.LOCAL_NED, CoordinateFrame.LOCAL_OFFSET_NED
FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = CoordinateFrame.BODY_NED, CoordinateFrame.BODY_OFFSET_NED
_AP_LOCAL_FRAMES = frozenset((FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED))
_BODY = frozenset((FRAME_BODY_NED, FRAME_BODY_OFFSET_NED))
_AP_GLOBAL_FRAMES = ABSOLUTE_FRAMES | RELATIVE_FRAMES | TERRAIN_FRAMES
_PX4_GLOBAL_FRAMES = frozenset((geodesy.FRAME_GLOBAL_INT, geodesy.FRAME_GLOBAL_RELATIVE_ALT_INT,
                                geodesy.FRAME_GLOBAL_TERRAIN_ALT_INT))


def _groups(autopilot: Optional[int], msgid: int, frame: int, m: int) -> tuple:
    """(has position, has velocity, has acceleration) that the autopilot takes from a
    setpoint of this message, frame and type_mask, or (None, why) when it takes none.
    A ``why`` ending in "(rejected)": the vehicle keeps its previous setpoint."""
    if autopilot == AUTOPILOT_ARDUPILOT:
        has = tuple(not m & bits for bits in _GROUPS)
        if has[2] and m & FORCE_SET:
            return None, "force setpoint (GUIDED stops)"
        if msgid == MSG_LOCAL:
            if frame not in _AP_LOCAL_FRAMES:
                return None, f"frame {frame}: not a frame GUIDED accepts (the vehicle stops)"
        elif has[0]:
            if frame not in _AP_GLOBAL_FRAMES:
                return None, f"frame {frame}: not a global frame (GUIDED stops)"
            if has[1] and frame in TERRAIN_FRAMES:
                return None, "position + velocity above terrain (GUIDED stops)"
            if has[1]:
                has = (True, True, False)  # set_pos_vel_NEU_m: the acceleration is not used
        if tuple(int(h) for h in has) not in _GUIDED_OK:
            return None, f"type_mask {m:#x}: not a combination GUIDED accepts (the vehicle stops)"
        return has, "ok"
    groups = [m & bits for bits in _GROUPS]
    if msgid == MSG_GLOBAL and groups[0] not in (0, POSITION_IGNORE):
        groups[0] = POSITION_IGNORE  # any position bit: the whole position is NaN
    if any(g not in (0, bits) for g, bits in zip(groups, _GROUPS)):
        return None, f"type_mask {m:#x}: a partly masked group (rejected)"
    has = tuple(g == 0 for g in groups)
    if msgid == MSG_LOCAL:
        if frame == FRAME_BODY_NED:
            has = (False, has[1], has[2])  # PX4: position NaN, velocity and acceleration rotated
        elif frame != FRAME_LOCAL_NED:
            return None, f"frame {frame} unsupported (rejected)"
    elif has[0] and frame not in _PX4_GLOBAL_FRAMES:
        return None, f"invalid coordinate frame {frame} (rejected)"
    if has[2] and m & FORCE_SET:
        return None, "force setpoint (rejected)"
    if not any(has):
        return None, f"type_mask {m:#x}: no field (rejected)"
    return has, "ok"


_KINDS: dict = {}  # (autopilot, msgid, frame, type_mask) -> _groups(...): a GCS uses a handful


class SetpointContext:
    """What the guard knows of a vehicle when one of its setpoints arrives: its geodetic
    anchors (``geodesy.VehicleGeo``), the vehicle time of arrival and its attitude
    sample.  The pose is computed only for a relative frame, once."""

    __slots__ = ("geo", "t", "attitude", "_pose")

    def __init__(self, geo, t: Optional[float], attitude=None):
        self.geo = geo
        self.t = t
        self.attitude = attitude
        self._pose = None

    def pose(self):
        if self._pose is None:
            self._pose = self.geo.pose(self.t, self.attitude)
        return self._pose


class Placement:
    """How the GCS's setpoint maps to local NED, so a corrected reference can be written back
    in the GCS's own form: ``position = Rp @ wire + offset`` (local and body frames) or the
    ``GlobalConversion`` (global frames); velocity and acceleration ``Rva @ wire``."""

    __slots__ = ("msgid", "frame", "offset", "Rp", "Rva", "conv", "yaw_offset")

    def __init__(self, msgid: int, frame: int, offset=None, Rp=None, Rva=None, conv=None, yaw_offset=0.0):
        self.msgid, self.frame = msgid, frame
        self.offset, self.Rp, self.Rva, self.conv, self.yaw_offset = offset, Rp, Rva, conv, yaw_offset

    @property
    def is_global(self) -> bool:
        return self.conv is not None

    def position_to_wire(self, p):
        """Local NED -> the message's position fields: (lat_int, lon_int, alt) or (x, y, z)."""
        if self.conv is not None:
            return self.conv.to_global(p)
        q = np.asarray(p, dtype=float)
        if self.offset is not None:
            q = q - self.offset
        if self.Rp is not None:
            q = self.Rp.T @ q
        return tuple(float(c) for c in q)

    def vector_to_wire(self, vec):
        q = np.asarray(vec, dtype=float)
        if self.Rva is not None:
            q = self.Rva.T @ q
        return tuple(float(c) for c in q)


LOCAL_PLACEMENT = Placement(MSG_LOCAL, FRAME_LOCAL_NED)


class Interpretation:
    __slots__ = ("ref", "why", "placement")

    def __init__(self, ref, why: str, placement: Optional[Placement] = None):
        self.ref, self.why, self.placement = ref, why, placement


def _yaw_rotation(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))


def interpret(sp, autopilot: Optional[int], ctx: Optional[SetpointContext] = None) -> Interpretation:
    """The reference a vehicle of this autopilot family takes from ``sp`` (a decoded
    SET_POSITION_TARGET_LOCAL_NED or _GLOBAL_INT) and how to write one back in its form.

    ``ref`` None with ``why``: the vehicle rejects it (PX4: keeps the previous setpoint;
    ``why`` ends in "(rejected)") or does something the guard cannot model (ArduPilot
    stop, a frame whose anchor or pose the guard does not know, terrain altitude)."""
    msgid = sp.MSG_ID
    frame = sp.coordinate_frame
    key = (autopilot, msgid, frame, sp.type_mask)
    kind = _KINDS.get(key)
    if kind is None:
        kind = _KINDS[key] = _groups(*key)
    has, why = kind
    if has is None:
        return Interpretation(None, why)
    is_ap = autopilot == AUTOPILOT_ARDUPILOT
    placement = LOCAL_PLACEMENT
    p = v = a = None
    if msgid == MSG_GLOBAL:
        if has[0]:
            if frame in TERRAIN_FRAMES:
                return Interpretation(None, "terrain-relative altitude: the guard does not know the terrain's "
                                            "height (detect-only: not modelled, not rewritten)")
            geo = None if ctx is None else ctx.geo
            origin = None if geo is None else geo.origin(autopilot)
            if origin is None:
                return Interpretation(None, "global setpoint: the vehicle's origin is not known yet")
            if frame in RELATIVE_FRAMES and geo.home_alt is None:
                return Interpretation(None, "relative altitude: home's altitude is not known yet")
            conv = GlobalConversion(autopilot, frame, origin, geo.home_alt)
            placement = Placement(msgid, frame, conv=conv)
            p = conv.to_local(sp.lat_int, sp.lon_int, sp.alt)
            if not math.isfinite(float(p.sum())):
                return Interpretation(None, "non-finite position")
        else:
            placement = Placement(msgid, frame)  # velocity / acceleration only: NED in any frame
    else:
        if has[0] and not math.isfinite(sp.x + sp.y + sp.z):
            return Interpretation(None, "non-finite position")
        if frame != FRAME_LOCAL_NED:
            pose = None if ctx is None else ctx.pose()
            if frame in _BODY and (pose is None or pose.yaw is None):
                return Interpretation(None, f"frame {frame}: the vehicle's attitude is not known yet")
            if is_ap:
                R = _yaw_rotation(pose.yaw) if frame in _BODY else None
                if has[0] and (pose is None or pose.p is None):
                    return Interpretation(None, f"frame {frame}: the vehicle's position is not known yet")
                placement = Placement(msgid, frame, offset=pose.p if has[0] else None, Rp=R, Rva=R,
                                      yaw_offset=pose.yaw if frame in _BODY else 0.0)
            else:  # PX4 BODY_NED
                placement = Placement(msgid, frame, Rva=rotation(pose.roll, pose.pitch, pose.yaw))
        if has[0]:
            p = np.array((sp.x, sp.y, sp.z))
            if placement.Rp is not None:
                p = placement.Rp @ p
            if placement.offset is not None:
                p = p + placement.offset
    if has[1]:
        if not math.isfinite(sp.vx + sp.vy + sp.vz):
            return Interpretation(None, "non-finite velocity")
        v = np.array((sp.vx, sp.vy, sp.vz))
        if placement.Rva is not None:
            v = placement.Rva @ v
    if has[2]:
        if not math.isfinite(sp.afx + sp.afy + sp.afz):
            return Interpretation(None, "non-finite acceleration")
        a = np.array((sp.afx, sp.afy, sp.afz))
        if placement.Rva is not None:
            a = placement.Rva @ a
    yaw = None
    if not sp.type_mask & YAW_IGNORE and math.isfinite(sp.yaw):
        yaw = float(sp.yaw) + (placement.yaw_offset if is_ap else 0.0)
    return Interpretation(Reference.trusted(p, v, a, yaw), "ok", placement)  # finite float 3-arrays


def interpret_setpoint(sp, autopilot: Optional[int], ctx: Optional[SetpointContext] = None
                       ) -> tuple[Optional[Reference], str]:
    """``interpret`` as (Reference or None, why); see the module docstring."""
    it = interpret(sp, autopilot, ctx)
    return it.ref, it.why


def reference_holds(autopilot: Optional[int], ref: Optional[Reference]) -> bool:
    """Does the vehicle keep flying to ``ref`` without new setpoints?  ArduPilot GUIDED
    holds a position target (no velocity, no acceleration) until the next one
    (mode_guided.cpp: only velocity and acceleration targets time out, GUID_TIMEOUT);
    PX4 offboard needs a stream (COM_OF_LOSS_T)."""
    return (autopilot == AUTOPILOT_ARDUPILOT and ref is not None and ref.position is not None
            and ref.velocity is None and ref.acceleration is None)
