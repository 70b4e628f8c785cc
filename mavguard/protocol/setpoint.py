"""Setpoint semantics of SET_POSITION_TARGET_LOCAL_NED and _GLOBAL_INT, and rewriting one.

``type_mask`` (POSITION_TARGET_TYPEMASK) has one bit per field and a set bit
means *ignore* that field: x, y, z = 0x1, 0x2, 0x4; vx, vy, vz = 0x8, 0x10, 0x20;
afx, afy, afz = 0x40, 0x80, 0x100; 0x200 = the af fields are a force, not an
acceleration; 0x400 = ignore yaw; 0x800 = ignore yaw rate.  Bits above 0x800 are
not defined by common.xml (PX4 once used 0x1000-0x4000 for takeoff/land/loiter/
idle); they are reported in ``other_bits`` and kept unchanged on rewrite.

Masks seen in the field:
  2552 (0x9F8)  position + yaw (MAVSDK ``set_position_ned``)
  3576 (0xDF8)  position only
  3527 (0xDC7)  velocity only
  3135 (0xC3F)  acceleration only
  3520 (0xDC0)  position + velocity
  3072 (0xC00)  position + velocity + acceleration

The values are expressed in ``coordinate_frame``: MAV_FRAME_LOCAL_NED (1) is
absolute in the local NED frame, LOCAL_OFFSET_NED (7) is relative to the current
position, BODY_NED (8) and BODY_OFFSET_NED (9) are body-aligned.  LOCAL_NED carries
the absolute desired trajectory p_d directly; the others become one with the vehicle's
pose when it receives them (``proxy.autopilot``).

SET_POSITION_TARGET_GLOBAL_INT (86) has the same type_mask and fields, but its
position is lat_int / lon_int (1e-7 degree) and alt in metres, in ``GlobalFrame``:
GLOBAL_INT (5, AMSL), GLOBAL_RELATIVE_ALT_INT (6, above home), GLOBAL_TERRAIN_ALT_INT
(11, above the terrain), or their float-named twins 0, 3, 10 that ArduPilot also
accepts; velocity and acceleration are NED.  ``replace_setpoint`` rewrites either.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from typing import Optional, Sequence, Union

from .errors import LocalProtocolError, RemoteProtocolError, SigningKeyRequired
from .frames import IFLAG_SIGNED, CrcStatus, Frame, build_frame, parse_frame
from .globalpos import SetPositionTargetGlobalInt
from .messages import SetPositionTargetLocalNed
from .signing import sign_frame, signature_valid

__all__ = [
    "TypeMask",
    "CoordinateFrame",
    "GlobalFrame",
    "POSITION_IGNORE",
    "VELOCITY_IGNORE",
    "ACCELERATION_IGNORE",
    "FORCE_SET",
    "YAW_IGNORE",
    "YAW_RATE_IGNORE",
    "MASK_POSITION_YAW",
    "MASK_POSITION",
    "MASK_VELOCITY",
    "MASK_ACCELERATION",
    "MASK_POSITION_VELOCITY",
    "MASK_POSITION_VELOCITY_ACCELERATION",
    "SetpointContent",
    "setpoint_content",
    "replace_setpoint",
]


class TypeMask(enum.IntFlag):
    """POSITION_TARGET_TYPEMASK bits (set = ignore the field)."""

    X_IGNORE = 0x1
    Y_IGNORE = 0x2
    Z_IGNORE = 0x4
    VX_IGNORE = 0x8
    VY_IGNORE = 0x10
    VZ_IGNORE = 0x20
    AX_IGNORE = 0x40
    AY_IGNORE = 0x80
    AZ_IGNORE = 0x100
    FORCE_SET = 0x200
    YAW_IGNORE = 0x400
    YAW_RATE_IGNORE = 0x800


POSITION_IGNORE = 0x007
VELOCITY_IGNORE = 0x038
ACCELERATION_IGNORE = 0x1C0
FORCE_SET = 0x200
YAW_IGNORE = 0x400
YAW_RATE_IGNORE = 0x800
_DEFINED = 0xFFF

MASK_POSITION_YAW = 2552
MASK_POSITION = 3576
MASK_VELOCITY = 3527
MASK_ACCELERATION = 3135
MASK_POSITION_VELOCITY = 3520
MASK_POSITION_VELOCITY_ACCELERATION = 3072


class CoordinateFrame(enum.IntEnum):
    """MAV_FRAME values that SET_POSITION_TARGET_LOCAL_NED uses."""

    LOCAL_NED = 1
    LOCAL_OFFSET_NED = 7
    BODY_NED = 8
    BODY_OFFSET_NED = 9
    BODY_FRD = 12
    LOCAL_FRD = 20
    LOCAL_FLU = 21


class GlobalFrame(enum.IntEnum):
    """MAV_FRAME values of SET_POSITION_TARGET_GLOBAL_INT (GCS_Mavlink.cpp accepts all six;
    PX4's mavlink_receiver.cpp the three _INT ones)."""

    GLOBAL = 0
    GLOBAL_RELATIVE_ALT = 3
    GLOBAL_INT = 5
    GLOBAL_RELATIVE_ALT_INT = 6
    GLOBAL_TERRAIN_ALT = 10
    GLOBAL_TERRAIN_ALT_INT = 11


Axes = tuple[Optional[float], Optional[float], Optional[float]]


def _axes(mask: int, bit: int, a: float, b: float, c: float) -> Optional[Axes]:
    """The three values of a group with None on ignored axes; None if all are ignored."""
    if mask & (bit * 7) == bit * 7:
        return None
    return (None if mask & bit else a, None if mask & (bit << 1) else b, None if mask & (bit << 2) else c)


@dataclass(frozen=True, slots=True)
class SetpointContent:
    """What a setpoint asks for, per type_mask.

    ``position``, ``velocity``, ``acceleration``: None if all three axes are
    ignored, else a 3-tuple with None on each ignored axis.  ``is_force``: the
    acceleration fields carry a force (bit 0x200).
    """

    type_mask: int
    coordinate_frame: int
    position: Optional[Axes]
    velocity: Optional[Axes]
    acceleration: Optional[Axes]
    is_force: bool
    yaw: Optional[float]
    yaw_rate: Optional[float]

    @property
    def has_position(self) -> bool:
        return self.position is not None and None not in self.position

    @property
    def has_velocity(self) -> bool:
        return self.velocity is not None and None not in self.velocity

    @property
    def has_acceleration(self) -> bool:
        return self.acceleration is not None and None not in self.acceleration

    @property
    def present(self) -> tuple[str, ...]:
        """Names of the groups with at least one axis used, e.g. ('position', 'yaw')."""
        names = ("position", "velocity", "acceleration", "yaw", "yaw_rate")
        return tuple(n for n in names if getattr(self, n) is not None)

    @property
    def other_bits(self) -> int:
        return self.type_mask & ~_DEFINED

    @property
    def frame(self) -> Union[CoordinateFrame, int]:
        try:
            return CoordinateFrame(self.coordinate_frame)
        except ValueError:
            return self.coordinate_frame

    @property
    def is_absolute_local(self) -> bool:
        """Position is an absolute point of the local NED frame (MAV_FRAME_LOCAL_NED)."""
        return self.coordinate_frame == CoordinateFrame.LOCAL_NED


def setpoint_content(sp: SetPositionTargetLocalNed) -> SetpointContent:
    """Interpret a decoded setpoint's type_mask."""
    m = sp.type_mask
    return SetpointContent(
        type_mask=m,
        coordinate_frame=sp.coordinate_frame,
        position=_axes(m, 0x1, sp.x, sp.y, sp.z),
        velocity=_axes(m, 0x8, sp.vx, sp.vy, sp.vz),
        acceleration=_axes(m, 0x40, sp.afx, sp.afy, sp.afz),
        is_force=bool(m & FORCE_SET),
        yaw=None if m & YAW_IGNORE else sp.yaw,
        yaw_rate=None if m & YAW_RATE_IGNORE else sp.yaw_rate,
    )


_MSG = SetPositionTargetLocalNed
_MSG_GLOBAL = SetPositionTargetGlobalInt
_SIZE = _MSG._STRUCT.size  # 53, both messages
_VEC = struct.Struct("<fff")
_LATLONALT = struct.Struct("<iif")
_U16 = struct.Struct("<H")
_F32_MAX = 3.4028234663852886e38
# byte offsets in the payload (wire order: time_boot_ms, x..z, vx..vz, afx..afz, yaw, yaw_rate, type_mask, ...)
_OFF_POSITION, _OFF_VELOCITY, _OFF_ACCELERATION, _OFF_TYPE_MASK = 4, 16, 28, 48


def _vector(name: str, value: Sequence[float]) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise LocalProtocolError(f"{name} must be three numbers, got {value!r}") from exc
    for v in (x, y, z):
        if not math.isfinite(v) or abs(v) > _F32_MAX:
            raise LocalProtocolError(f"{name} must be finite float32 values, got {value!r}")
    return x, y, z


def _latlonalt(value) -> tuple[int, int, float]:
    try:
        lat, lon, alt = value
        lat_i, lon_i, alt_f = int(lat), int(lon), float(alt)
    except (TypeError, ValueError) as exc:
        raise LocalProtocolError(f"position must be (lat_int, lon_int, alt), got {value!r}") from exc
    if lat_i != lat or lon_i != lon or not (-900000000 <= lat_i <= 900000000 and -1800000000 <= lon_i <= 1800000000):
        raise LocalProtocolError(f"lat_int / lon_int must be 1e-7 degree integers in range, got {value!r}")
    if not math.isfinite(alt_f) or abs(alt_f) > _F32_MAX:
        raise LocalProtocolError(f"alt must be a finite float32, got {value!r}")
    return lat_i, lon_i, alt_f


def replace_setpoint(
    frame: Union[Frame, bytes],
    position: Optional[Sequence[float]] = None,
    velocity: Optional[Sequence[float]] = None,
    acceleration: Optional[Sequence[float]] = None,
    type_mask: Optional[int] = None,
    *,
    signing_key: Optional[bytes] = None,
) -> bytes:
    """A new SET_POSITION_TARGET_LOCAL_NED (or _GLOBAL_INT) frame with some fields replaced.

    For SET_POSITION_TARGET_GLOBAL_INT, ``position`` is (lat_int, lon_int, alt): two
    int32 1e-7 degree values and the altitude in metres.

    Every other payload byte is copied from the original (so NaNs in ignored
    fields, time_boot_ms, targets, frame and yaw keep their exact bits); header
    fields sysid, compid, seq, version and v2 flags are kept; the CRC is
    recomputed; a v2 payload is zero-truncated as pymavlink does; a v1 payload is
    sent full length.  Payload bytes past the known 53 (a newer definition's
    extensions) are kept.

    type_mask: ``type_mask`` if given, else the original, with the ignore bits
    of each supplied group cleared (supplying ``acceleration`` also clears the
    force bit: the values are accelerations).  A given ``type_mask`` that marks a
    supplied group as ignored is a contradiction (``LocalProtocolError``).

    Signed frames: without ``signing_key`` -> ``SigningKeyRequired``.  With it, the
    original signature must verify (``RemoteProtocolError`` otherwise, so a
    forged frame is never re-signed), and the new frame is signed with the
    original's link_id and timestamp.  The original is not forwarded, so the
    receiver sees the stream's timestamps exactly as the sender produced them
    and no replay window is disturbed.
    """
    if not isinstance(frame, Frame):
        frame = parse_frame(frame)
    if frame.msgid == _MSG.MSG_ID:
        cls = _MSG
    elif frame.msgid == _MSG_GLOBAL.MSG_ID:
        cls = _MSG_GLOBAL
    else:
        raise LocalProtocolError(f"not a SET_POSITION_TARGET_LOCAL_NED or _GLOBAL_INT frame: {frame!r}")
    if frame.crc_status is not CrcStatus.OK and not frame.check_crc(cls.CRC_EXTRA):
        raise RemoteProtocolError(f"bad CRC on setpoint frame {frame!r}")
    if frame.signed:
        if signing_key is None:
            raise SigningKeyRequired(f"setpoint frame is signed and no signing key was given: {frame!r}")
        if not signature_valid(frame, signing_key):
            raise RemoteProtocolError(f"setpoint frame's signature does not verify: {frame!r}")

    payload = bytearray(frame.payload)
    if len(payload) < _SIZE:
        payload.extend(bytes(_SIZE - len(payload)))
    mask = _U16.unpack_from(payload, _OFF_TYPE_MASK)[0] if type_mask is None else type_mask
    if not 0 <= mask <= 0xFFFF:
        raise LocalProtocolError(f"type_mask {mask} does not fit uint16")
    for name, value, offset, bits in (
        ("position", position, _OFF_POSITION, POSITION_IGNORE),
        ("velocity", velocity, _OFF_VELOCITY, VELOCITY_IGNORE),
        ("acceleration", acceleration, _OFF_ACCELERATION, ACCELERATION_IGNORE | FORCE_SET),
    ):
        if value is None:
            continue
        if type_mask is not None and type_mask & bits:
            raise LocalProtocolError(f"type_mask {type_mask:#x} ignores the {name} being set")
        if cls is _MSG_GLOBAL and offset == _OFF_POSITION:
            _LATLONALT.pack_into(payload, offset, *_latlonalt(value))
        else:
            _VEC.pack_into(payload, offset, *_vector(name, value))
        mask &= ~bits
    _U16.pack_into(payload, _OFF_TYPE_MASK, mask)

    version = frame.version
    out = build_frame(
        frame.msgid,
        bytes(payload),
        sysid=frame.sysid,
        compid=frame.compid,
        seq=frame.seq,
        version=version,
        incompat_flags=frame.incompat_flags & ~IFLAG_SIGNED,
        compat_flags=frame.compat_flags,
        crc_extra=cls.CRC_EXTRA,
    )
    if frame.signed:
        out = sign_frame(out, signing_key, frame.link_id, frame.timestamp, cls.CRC_EXTRA)
    return out
