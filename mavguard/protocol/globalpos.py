"""The global-frame messages the guard decodes: a GCS's SET_POSITION_TARGET_GLOBAL_INT and
the vehicle's geodetic anchors (GLOBAL_POSITION_INT, GPS_GLOBAL_ORIGIN, HOME_POSITION).

Same layout rules as ``messages`` (fields in wire order, v2 zero-truncation padded,
extensions zero when absent); the tests check each format against pymavlink's.

* SET_POSITION_TARGET_GLOBAL_INT (86): lat_int / lon_int in 1e-7 degrees, alt in metres
  (AMSL, above home or above terrain by ``coordinate_frame``), velocity and
  acceleration NED, yaw and yaw_rate, the type_mask of SET_POSITION_TARGET_LOCAL_NED.
* GLOBAL_POSITION_INT (33): the vehicle's position, lat / lon 1e-7 deg, alt AMSL mm,
  relative_alt (above home) mm; so alt - relative_alt is home's altitude.
* GPS_GLOBAL_ORIGIN (49): the origin of the vehicle's local NED frame (ArduPilot's EKF
  origin, PX4's local position reference), alt AMSL mm.
* HOME_POSITION (242): home, geodetic and in the local frame (x, y, z).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import ClassVar, Optional, Union

from .errors import RemoteProtocolError
from .frames import CrcStatus, Frame
from .messages import Message

__all__ = ["SetPositionTargetGlobalInt", "GlobalPositionInt", "GpsGlobalOrigin", "HomePosition",
           "GLOBAL_DECODERS", "decode_global"]


@dataclass(frozen=True, slots=True)
class SetPositionTargetGlobalInt(Message):
    MSG_ID: ClassVar[int] = 86
    NAME: ClassVar[str] = "SET_POSITION_TARGET_GLOBAL_INT"
    CRC_EXTRA: ClassVar[int] = 5
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IiifffffffffHBBB")
    time_boot_ms: int
    lat_int: int
    lon_int: int
    alt: float
    vx: float
    vy: float
    vz: float
    afx: float
    afy: float
    afz: float
    yaw: float
    yaw_rate: float
    type_mask: int
    target_system: int
    target_component: int
    coordinate_frame: int


@dataclass(frozen=True, slots=True)
class GlobalPositionInt(Message):
    MSG_ID: ClassVar[int] = 33
    NAME: ClassVar[str] = "GLOBAL_POSITION_INT"
    CRC_EXTRA: ClassVar[int] = 104
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IiiiihhhH")
    time_boot_ms: int
    lat: int
    lon: int
    alt: int
    relative_alt: int
    vx: int
    vy: int
    vz: int
    hdg: int


@dataclass(frozen=True, slots=True)
class GpsGlobalOrigin(Message):
    MSG_ID: ClassVar[int] = 49
    NAME: ClassVar[str] = "GPS_GLOBAL_ORIGIN"
    CRC_EXTRA: ClassVar[int] = 39
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<iiiQ")
    latitude: int
    longitude: int
    altitude: int
    time_usec: int = 0


@dataclass(frozen=True, slots=True)
class HomePosition(Message):
    """HOME_POSITION; ``q`` (four floats) and approach_* are decoded and not used."""

    MSG_ID: ClassVar[int] = 242
    NAME: ClassVar[str] = "HOME_POSITION"
    CRC_EXTRA: ClassVar[int] = 104
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<iii10fQ")
    latitude: int
    longitude: int
    altitude: int
    x: float
    y: float
    z: float
    q0: float
    q1: float
    q2: float
    q3: float
    approach_x: float
    approach_y: float
    approach_z: float
    time_usec: int = 0


AnyGlobal = Union[SetPositionTargetGlobalInt, GlobalPositionInt, GpsGlobalOrigin, HomePosition]

#: msgid -> class, for the ids this module decodes.
GLOBAL_DECODERS: dict[int, type] = {
    cls.MSG_ID: cls for cls in (SetPositionTargetGlobalInt, GlobalPositionInt, GpsGlobalOrigin, HomePosition)}


def decode_global(frame: Frame) -> Optional[AnyGlobal]:
    """Decode ``frame`` if it is one of ``GLOBAL_DECODERS``, else None (CRC checked as
    ``messages.decode`` does)."""
    cls = GLOBAL_DECODERS.get(frame.msgid)
    if cls is None:
        return None
    if frame.crc_status is not CrcStatus.OK and not frame.check_crc(cls.CRC_EXTRA):
        raise RemoteProtocolError(f"bad CRC on {cls.NAME} frame {frame!r}")
    return cls.from_payload(frame.payload)
