"""The setpoint envelope: what a setpoint may ask of the vehicle, checked before it is sent.

``SetpointEnvelope`` holds the ``[envelope]`` configuration (``config.EnvelopeSection``)
and judges one setpoint frame (``check``): None when it is inside, else ``Violation``
(the field, its value, the limit, a one-line text).  The link gate (``gates.py``)
drops a GCS setpoint that is outside, so the vehicle keeps the last good one; the
guard keeps that one as its reference too (it never sees the dropped frame).

What is checked, on the fields the type_mask marks as used (an ignored field may hold
anything, NaN included: MAVSDK sends NaN there):

* SET_POSITION_TARGET_LOCAL_NED: every used field finite; in MAV_FRAME_LOCAL_NED the
  position inside the geofence (a cylinder of ``radius`` around ``center``, or the box
  ``box_min`` .. ``box_max``, both in local NED metres around the local origin) and its
  altitude (-z) within ``min_altitude`` .. ``max_altitude``; in every frame the norm of
  the velocity feed-forward <= ``max_speed``, of the acceleration feed-forward <=
  ``max_accel`` (not for a force setpoint: other units), |yaw_rate| <= ``max_rate``.
  Offset and body frames are relative to where the vehicle is: no fence for them.
* SET_POSITION_TARGET_GLOBAL_INT and SET_ATTITUDE_TARGET: every used field finite.
  (Geofence and bounds for these need the home position, which the guard does not read
  yet; docs/security.md, "What it does not stop".)

``clip_local_ned`` is the other half: the guard's own compensation never sends a
setpoint outside the envelope.  ``ClippingCompensation`` wraps the compensate stage's
hot-path rewrite and ``clip_outgoing`` the correction refreshes the guard sends itself
(``Guard.outgoing``): a corrected position is moved onto the fence, a velocity or
acceleration scaled down to its bound, and the event says what was clipped.  The engine
hears what was actually sent (``Setpoint.sent`` / the refresh's ``sent`` callback decode
the clipped frame), so its model of the vehicle's command stays true.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

from pymavlink.dialects.v20 import ardupilotmega as _M

from mavguard.protocol.errors import ProtocolError
from mavguard.protocol.frames import Frame, parse_frame
from mavguard.protocol.setpoint import FORCE_SET, YAW_IGNORE, YAW_RATE_IGNORE, replace_setpoint

__all__ = ["SetpointEnvelope", "Violation", "ClippingCompensation", "ENVELOPE_IDS", "MSG_LOCAL_NED",
           "MSG_GLOBAL_INT", "MSG_ATTITUDE_TARGET", "local_ned_fields"]

MSG_LOCAL_NED = _M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
MSG_GLOBAL_INT = _M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT
MSG_ATTITUDE_TARGET = _M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
#: the setpoint messages the envelope judges
ENVELOPE_IDS = frozenset((MSG_LOCAL_NED, MSG_GLOBAL_INT, MSG_ATTITUDE_TARGET))
FRAME_LOCAL_NED = _M.MAV_FRAME_LOCAL_NED

# payload layouts, as pymavlink packs them (wire order)
_LOCAL = _M.MAVLink_set_position_target_local_ned_message.unpacker  # <IfffffffffffHBBB
_GLOBAL = _M.MAVLink_set_position_target_global_int_message.unpacker  # <IiifffffffffHBBB
_ATT = _M.MAVLink_set_attitude_target_message.unpacker  # <I4fffffBBB
_ATT_RATE_IGNORE = (1, 2, 4)
_ATT_THROTTLE_IGNORE = 64
_ATT_ATTITUDE_IGNORE = 128
_AXES = ("x", "y", "z")
_FIELDS_LOCAL = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz")
_INSET = 1e-3  # m: a clipped position lands this far inside the fence


def _payload(frame: Frame, size: int) -> bytes:
    p = frame.payload
    return p + bytes(size - len(p)) if len(p) < size else p[:size]


def local_ned_fields(frame: Frame) -> tuple:
    """The SET_POSITION_TARGET_LOCAL_NED payload as pymavlink's field tuple (padded)."""
    return _LOCAL.unpack(_payload(frame, _LOCAL.size))


@dataclass(frozen=True)
class Violation:
    """Why a setpoint is outside the envelope: the field, its value and the rule."""

    field: str
    value: float
    text: str

    def __str__(self) -> str:
        return self.text


def _fmt(x: float) -> str:
    return f"{x:.6g}"


class SetpointEnvelope:
    """``[envelope]`` as checks on setpoint frames and as a clip of the guard's own."""

    def __init__(self, section):
        s = section
        self.enabled = bool(s.enabled)
        self.fence = s.fence
        self.center = (float(s.center[0]), float(s.center[1]))
        self.radius = float(s.radius)
        self.box_min = (float(s.box_min[0]), float(s.box_min[1]))
        self.box_max = (float(s.box_max[0]), float(s.box_max[1]))
        self.min_altitude = float(s.min_altitude)
        self.max_altitude = float(s.max_altitude)
        self.max_speed = float(s.max_speed)
        self.max_accel = float(s.max_accel)
        self.max_rate = float(s.max_rate)

    def describe(self) -> dict:
        """The envelope in force (the ready line, docs/security.md)."""
        fence = ({"fence": "cylinder", "center": list(self.center), "radius": self.radius}
                 if self.fence == "cylinder" else
                 {"fence": "box", "box_min": list(self.box_min), "box_max": list(self.box_max)}
                 if self.fence == "box" else {"fence": "none"})
        return {"enabled": self.enabled, **fence, "min_altitude": self.min_altitude,
                "max_altitude": self.max_altitude, "max_speed": self.max_speed, "max_accel": self.max_accel,
                "max_rate": self.max_rate}

    # -- checks ------------------------------------------------------------------------
    def check(self, frame: Frame) -> Optional[Violation]:
        """None if the setpoint frame is inside the envelope (or not a setpoint)."""
        if not self.enabled:
            return None
        mid = frame.msgid
        if mid == MSG_LOCAL_NED:
            return self.check_local_ned(local_ned_fields(frame))
        if mid == MSG_GLOBAL_INT:
            return self._check_global_int(_GLOBAL.unpack(_payload(frame, _GLOBAL.size)))
        if mid == MSG_ATTITUDE_TARGET:
            return self._check_attitude(_ATT.unpack(_payload(frame, _ATT.size)))
        return None

    def check_local_ned(self, f: tuple) -> Optional[Violation]:
        """``f``: SET_POSITION_TARGET_LOCAL_NED's fields in pymavlink's order."""
        mask, coord = f[12], f[15]
        if not math.isfinite(f[1] + f[2] + f[3] + f[4] + f[5] + f[6] + f[7] + f[8] + f[9] + f[10] + f[11]):
            why = self._non_finite(f, mask)  # some field is NaN or inf: is it a used one?
            if why is not None:
                return why
        if not mask & YAW_RATE_IGNORE and abs(f[11]) > self.max_rate:
            return Violation("yaw_rate", f[11], f"yaw_rate={_fmt(f[11])} rad/s beyond max_rate {_fmt(self.max_rate)}")
        if coord == FRAME_LOCAL_NED and mask & 7 != 7:
            v = self._position(f[1], f[2], f[3], [not mask & 1, not mask & 2, not mask & 4])
            if v is not None:
                return v
        if mask & 0x38 != 0x38:
            speed2 = f[4] * f[4] + f[5] * f[5] + f[6] * f[6] if not mask & 0x38 else _norm(f[4:7], mask, 3) ** 2
            if speed2 > self.max_speed * self.max_speed:
                speed = math.sqrt(speed2)
                return Violation("velocity", speed,
                                 f"velocity |{_fmt(speed)}| m/s beyond max_speed {_fmt(self.max_speed)}")
        if mask & 0x1C0 != 0x1C0 and not mask & FORCE_SET:
            acc2 = f[7] * f[7] + f[8] * f[8] + f[9] * f[9] if not mask & 0x1C0 else _norm(f[7:10], mask, 6) ** 2
            if acc2 > self.max_accel * self.max_accel:
                acc = math.sqrt(acc2)
                return Violation("acceleration", acc,
                                 f"acceleration |{_fmt(acc)}| m/s^2 beyond max_accel {_fmt(self.max_accel)}")
        return None

    @staticmethod
    def _non_finite(f: tuple, mask: int) -> Optional[Violation]:
        for i, name in enumerate(_FIELDS_LOCAL):  # x .. afz: bits 0..8
            if not mask & (1 << i) and not math.isfinite(f[1 + i]):
                return Violation(name, f[1 + i], f"{name}={_fmt(f[1 + i])} is not finite")
        if not mask & YAW_IGNORE and not math.isfinite(f[10]):
            return Violation("yaw", f[10], f"yaw={_fmt(f[10])} is not finite")
        if not mask & YAW_RATE_IGNORE and not math.isfinite(f[11]):
            return Violation("yaw_rate", f[11], f"yaw_rate={_fmt(f[11])} is not finite")
        return None

    def _position(self, x: float, y: float, z: float, used) -> Optional[Violation]:
        if used[2]:
            alt = -z
            if alt < self.min_altitude:
                return Violation("z", z, f"z={_fmt(z)} (altitude {_fmt(alt)} m) below min_altitude {_fmt(self.min_altitude)}")
            if alt > self.max_altitude:
                return Violation("z", z, f"z={_fmt(z)} (altitude {_fmt(alt)} m) above max_altitude {_fmt(self.max_altitude)}")
        if self.fence == "cylinder" and (used[0] or used[1]):
            dx = x - self.center[0] if used[0] else 0.0
            dy = y - self.center[1] if used[1] else 0.0
            d = math.hypot(dx, dy)
            if d > self.radius:
                name = "x" if not used[1] else "y" if not used[0] else "x,y"
                return Violation(name, d, f"{name}=({_fmt(x)}, {_fmt(y)}) {_fmt(d)} m from the fence centre, "
                                 f"beyond radius {_fmt(self.radius)}")
        elif self.fence == "box":
            for i, (name, val) in enumerate((("x", x), ("y", y))):
                if used[i] and not self.box_min[i] <= val <= self.box_max[i]:
                    return Violation(name, val, f"{name}={_fmt(val)} outside the fence box "
                                     f"[{_fmt(self.box_min[i])}, {_fmt(self.box_max[i])}]")
        return None

    def _check_global_int(self, f: tuple) -> Optional[Violation]:
        mask = f[12]
        names = ("alt", "vx", "vy", "vz", "afx", "afy", "afz")
        bits = (0x4, 0x8, 0x10, 0x20, 0x40, 0x80, 0x100)
        for name, bit, val in zip(names, bits, f[3:10]):
            if not mask & bit and not math.isfinite(val):
                return Violation(name, val, f"{name}={_fmt(val)} is not finite")
        for name, bit, val in (("yaw", YAW_IGNORE, f[10]), ("yaw_rate", YAW_RATE_IGNORE, f[11])):
            if not mask & bit and not math.isfinite(val):
                return Violation(name, val, f"{name}={_fmt(val)} is not finite")
        return None

    def _check_attitude(self, f: tuple) -> Optional[Violation]:
        mask = f[-1]
        if not mask & _ATT_ATTITUDE_IGNORE:
            for i in range(4):
                if not math.isfinite(f[1 + i]):
                    return Violation(f"q[{i}]", f[1 + i], f"q[{i}]={_fmt(f[1 + i])} is not finite")
        for i, (name, bit) in enumerate(zip(("body_roll_rate", "body_pitch_rate", "body_yaw_rate"), _ATT_RATE_IGNORE)):
            if not mask & bit and not math.isfinite(f[5 + i]):
                return Violation(name, f[5 + i], f"{name}={_fmt(f[5 + i])} is not finite")
        if not mask & _ATT_THROTTLE_IGNORE and not math.isfinite(f[8]):
            return Violation("thrust", f[8], f"thrust={_fmt(f[8])} is not finite")
        return None

    # -- the guard's own setpoints ------------------------------------------------------
    def clip_local_ned(self, f: tuple):
        """(position, velocity, acceleration, what) for a SET_POSITION_TARGET_LOCAL_NED
        field tuple the guard is about to send: each group moved inside the envelope
        (None: the group unchanged), ``what`` the clipped fields (empty: inside).
        A non-finite used field cannot be clipped: ``what`` is ``["non-finite"]`` and
        the caller must not send the frame."""
        if not self.enabled:
            return None, None, None, []
        mask, coord = f[12], f[15]
        used = [not mask & (1 << i) for i in range(9)]
        vals = f[1:10]
        if any(u and not math.isfinite(x) for u, x in zip(used, vals)):
            return None, None, None, ["non-finite"]
        what: list = []
        pos = vel = acc = None
        if coord == FRAME_LOCAL_NED and any(used[:3]):
            x, y, z = f[1], f[2], f[3]
            nx, ny, nz = x, y, z
            if used[2] and not -self.max_altitude <= z <= -self.min_altitude:
                # a millimetre inside, so the float32 on the wire cannot round back out
                nz = min(max(z, -self.max_altitude + _INSET), -self.min_altitude - _INSET)
            if self.fence == "cylinder":
                dx = x - self.center[0] if used[0] else 0.0
                dy = y - self.center[1] if used[1] else 0.0
                d = math.hypot(dx, dy)
                if d > self.radius:
                    k = max(self.radius - _INSET, 0.0) / d
                    nx = self.center[0] + dx * k if used[0] else x
                    ny = self.center[1] + dy * k if used[1] else y
            elif self.fence == "box":
                for i, val in enumerate((x, y)):
                    if used[i] and not self.box_min[i] <= val <= self.box_max[i]:
                        c = min(max(val, self.box_min[i] + _INSET), self.box_max[i] - _INSET)
                        nx, ny = (c, ny) if i == 0 else (nx, c)
            if (nx, ny, nz) != (x, y, z):
                pos = (nx, ny, nz)
                what += [n for n, a, b in zip(_AXES, (x, y, z), pos) if a != b]
        vel = _scaled(f[4:7], used[3:6], self.max_speed)
        if vel is not None:
            what.append("velocity")
        if not mask & FORCE_SET:
            acc = _scaled(f[7:10], used[6:9], self.max_accel)
            if acc is not None:
                what.append("acceleration")
        return pos, vel, acc, what


def _norm(vec, mask: int, bit0: int) -> float:
    s = 0.0
    for i in range(3):
        if not mask & (1 << (bit0 + i)):
            s += vec[i] * vec[i]
    return math.sqrt(s)


def _scaled(vec, used, limit: float):
    """``vec`` scaled down to norm ``limit`` over its used axes (None: within)."""
    n = math.sqrt(sum(v * v for v, u in zip(vec, used) if u))
    if n <= limit:
        return None
    k = limit / n * (1.0 - 1e-6)  # float32 on the wire must not round back over the bound
    return tuple(v * k if u else v for v, u in zip(vec, used))


class GcsTarget:
    @staticmethod
    def of(frame) -> Optional[int]:
        """target_system of a setpoint frame (84, 86: byte 50 of the payload)."""
        if frame is None:
            return None
        p = frame.payload
        off = 36 if frame.msgid == MSG_ATTITUDE_TARGET else 50
        return p[off] if off < len(p) else 0


class ClippingCompensation:
    """The compensate stage as the forwarding loop sees it (``enabled``, ``transform``),
    with every rewritten setpoint clipped into the envelope before it is sent.

    ``notify(v_sysid, what, before, after)`` is told each clip (the policy stage turns it
    into a ``compensation_clipped`` event).  A rewrite that holds a non-finite value is
    not sent: the GCS's own setpoint (inside the envelope: the gate checked it) goes
    instead, and the compensate stage fails open for that vehicle."""

    def __init__(self, compensate, envelope: SetpointEnvelope, notify=None):
        self.compensate = compensate
        self.envelope = envelope
        self.notify = notify or (lambda *a: None)
        self.clipped = 0

    @property
    def enabled(self) -> bool:
        return self.compensate.enabled

    def __getattr__(self, name):  # the stage's other attributes (lockstep reads a few)
        return getattr(self.compensate, name)

    def transform(self, sp, now: float):
        new = self.compensate.transform(sp, now)
        if new is None or not self.envelope.enabled:
            return new
        try:
            frame = parse_frame(new)
        except ProtocolError:
            return new
        if frame.msgid != MSG_LOCAL_NED:  # another setpoint form: only finiteness can be judged
            why = self.envelope.check(frame)
            if why is None:
                return new
            self._refuse(sp.frame, why.field)
            return None
        f = local_ned_fields(frame)
        pos, vel, acc, what = self.envelope.clip_local_ned(f)
        if not what:
            return new
        target = f[13]
        if what == ["non-finite"]:
            self._refuse(sp.frame, "non-finite", f)
            return None
        try:
            out = replace_setpoint(frame, position=pos, velocity=vel, acceleration=acc,
                                   signing_key=self.compensate.key)
        except ProtocolError:
            return None
        self.clipped += 1
        self.notify(target, what, f, local_ned_fields(parse_frame(out)))
        return out

    def _refuse(self, gcs_frame, field: str, fields=None) -> None:
        """A rewrite that cannot be made safe: not sent, the vehicle fails open."""
        target = GcsTarget.of(gcs_frame)
        g = getattr(self.compensate, "guard", None)
        v = g.target(target) if g is not None and target is not None else None
        if v is not None:
            g.fail_open(v, f"the corrected setpoint is not finite ({field})")
        self.notify(target, ["non-finite"], fields, None)

    def clip_outgoing(self, direction: int, msg):
        """``Guard.outgoing`` hook: a correction refresh the guard sends itself, clipped."""
        if not self.envelope.enabled:
            return msg
        mid = msg.get_msgId()
        if mid in (MSG_GLOBAL_INT, MSG_ATTITUDE_TARGET):
            f = tuple(getattr(msg, n) for n in msg.ordered_fieldnames)
            if mid == MSG_ATTITUDE_TARGET:
                f = (f[0], *f[1], *f[2:])
                why = self.envelope._check_attitude(f)
            else:
                why = self.envelope._check_global_int(f)
            if why is not None:
                self.notify(msg.target_system, ["non-finite"], None, None)
                return None
            return msg
        if mid != MSG_LOCAL_NED:
            return msg
        f = (msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz,
             msg.yaw, msg.yaw_rate, msg.type_mask, msg.target_system, msg.target_component,
             msg.coordinate_frame)
        pos, vel, acc, what = self.envelope.clip_local_ned(f)
        if not what:
            return msg
        if what == ["non-finite"]:
            self.notify(msg.target_system, what, f, None)
            return None  # not sent
        for names, vals in ((("x", "y", "z"), pos), (("vx", "vy", "vz"), vel), (("afx", "afy", "afz"), acc)):
            if vals is not None:
                for n, x in zip(names, vals):
                    setattr(msg, n, float(x))
        self.clipped += 1
        after = (msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz,
                 msg.yaw, msg.yaw_rate, msg.type_mask, msg.target_system, msg.target_component,
                 msg.coordinate_frame)
        self.notify(msg.target_system, what, f, after)
        return msg

