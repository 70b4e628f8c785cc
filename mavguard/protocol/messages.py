"""Selective decoding: only the message ids the guard needs, with ``struct``.

pymavlink's generic decoder builds a message object through several generic
steps per field; the guard needs a dozen messages and decodes them at telemetry
rate, so each gets a precompiled ``struct.Struct`` and a small frozen dataclass
with the field names of the MAVLink definition.

Layout rules relied on (MAVLink serialization spec):

- Fields are sent sorted by type size (8, 4, 2, 1 bytes; arrays by element
  size), stable within a size; extension fields come after, in definition order.
  The dataclass fields below are in that wire order; the tests check each format
  and field list against pymavlink's generated ``unpacker`` / ``ordered_fieldnames``.
- MAVLink 2 strips trailing zero bytes of the payload; the receiver pads with
  zeros up to the message length.  MAVLink 1 senders may omit the extension
  fields; they are padded the same way.  Bytes beyond the known length (a newer
  definition's extensions) are ignored, as the spec requires.
- ``char[N]`` fields are NUL-terminated unless they fill all N bytes.

Direction: towards the vehicle the guard reads SET_POSITION_TARGET_LOCAL_NED (84);
towards the GCS HEARTBEAT (0), SYSTEM_TIME (2), PARAM_VALUE (22), ATTITUDE (30),
LOCAL_POSITION_NED (32), COMMAND_ACK (77), POSITION_TARGET_LOCAL_NED (85) and
STATUSTEXT (253).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import ClassVar, Optional, Union

from .errors import LocalProtocolError, RemoteProtocolError
from .frames import CrcStatus, Frame

__all__ = [
    "Message",
    "Heartbeat",
    "SystemTime",
    "ParamValue",
    "Attitude",
    "LocalPositionNed",
    "CommandAck",
    "SetPositionTargetLocalNed",
    "PositionTargetLocalNed",
    "Statustext",
    "DECODERS",
    "decode",
    "decode_payload",
]


def _cstr(raw: bytes) -> str:
    return raw.split(b"\x00", 1)[0].decode("utf-8", errors="replace")


def _cbytes(text: str, size: int, field: str) -> bytes:
    raw = text.encode("utf-8")
    if len(raw) > size:
        raise LocalProtocolError(f"{field} is {len(raw)} bytes, at most {size} fit")
    return raw


class Message:
    """Base of the decoded messages: payload <-> fields, nothing else."""

    __slots__ = ()
    MSG_ID: ClassVar[int]
    NAME: ClassVar[str]
    CRC_EXTRA: ClassVar[int]
    _STRUCT: ClassVar[struct.Struct]

    @classmethod
    def from_payload(cls, payload: bytes) -> "Message":
        """Decode a payload as carried by a frame (zero-padded / cut to size)."""
        s = cls._STRUCT
        size = s.size
        if len(payload) != size:
            payload = payload[:size] if len(payload) > size else payload + bytes(size - len(payload))
        return cls(*s.unpack(payload))

    def to_payload(self) -> bytes:
        """Full-length payload (not truncated; ``frames.build_frame`` truncates)."""
        return self._STRUCT.pack(*[getattr(self, name) for name in self.__slots__])


@dataclass(frozen=True, slots=True)
class Heartbeat(Message):
    MSG_ID: ClassVar[int] = 0
    NAME: ClassVar[str] = "HEARTBEAT"
    CRC_EXTRA: ClassVar[int] = 50
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IBBBBB")
    custom_mode: int
    type: int
    autopilot: int
    base_mode: int
    system_status: int
    mavlink_version: int


@dataclass(frozen=True, slots=True)
class SystemTime(Message):
    MSG_ID: ClassVar[int] = 2
    NAME: ClassVar[str] = "SYSTEM_TIME"
    CRC_EXTRA: ClassVar[int] = 137
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<QI")
    time_unix_usec: int
    time_boot_ms: int


@dataclass(frozen=True, slots=True)
class ParamValue(Message):
    """PARAM_VALUE.  ``param_value`` is the float as sent; for integer parameters
    PX4 puts the integer's bytes in it and ArduPilot a float cast (PARAM_EXT rules
    differ), so interpreting it by ``param_type`` is the caller's business."""

    MSG_ID: ClassVar[int] = 22
    NAME: ClassVar[str] = "PARAM_VALUE"
    CRC_EXTRA: ClassVar[int] = 220
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<fHH16sB")
    param_value: float
    param_count: int
    param_index: int
    param_id: str
    param_type: int

    @classmethod
    def from_payload(cls, payload: bytes) -> "ParamValue":
        s = cls._STRUCT
        payload = (payload + bytes(s.size))[: s.size] if len(payload) != s.size else payload
        value, count, index, pid, ptype = s.unpack(payload)
        return cls(value, count, index, _cstr(pid), ptype)

    def to_payload(self) -> bytes:
        pid = _cbytes(self.param_id, 16, "param_id")
        return self._STRUCT.pack(self.param_value, self.param_count, self.param_index, pid, self.param_type)


@dataclass(frozen=True, slots=True)
class Attitude(Message):
    MSG_ID: ClassVar[int] = 30
    NAME: ClassVar[str] = "ATTITUDE"
    CRC_EXTRA: ClassVar[int] = 39
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<Iffffff")
    time_boot_ms: int
    roll: float
    pitch: float
    yaw: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float


@dataclass(frozen=True, slots=True)
class LocalPositionNed(Message):
    MSG_ID: ClassVar[int] = 32
    NAME: ClassVar[str] = "LOCAL_POSITION_NED"
    CRC_EXTRA: ClassVar[int] = 185
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<Iffffff")
    time_boot_ms: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float


@dataclass(frozen=True, slots=True)
class CommandAck(Message):
    """COMMAND_ACK; ``progress`` onwards are MAVLink 2 extensions (0 if absent)."""

    MSG_ID: ClassVar[int] = 77
    NAME: ClassVar[str] = "COMMAND_ACK"
    CRC_EXTRA: ClassVar[int] = 143
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<HBBiBB")
    command: int
    result: int
    progress: int = 0
    result_param2: int = 0
    target_system: int = 0
    target_component: int = 0


@dataclass(frozen=True, slots=True)
class SetPositionTargetLocalNed(Message):
    """SET_POSITION_TARGET_LOCAL_NED, the GCS's setpoint (see ``setpoint``)."""

    MSG_ID: ClassVar[int] = 84
    NAME: ClassVar[str] = "SET_POSITION_TARGET_LOCAL_NED"
    CRC_EXTRA: ClassVar[int] = 143
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IfffffffffffHBBB")
    time_boot_ms: int
    x: float
    y: float
    z: float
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
class PositionTargetLocalNed(Message):
    """POSITION_TARGET_LOCAL_NED, the setpoint the vehicle reports it is following."""

    MSG_ID: ClassVar[int] = 85
    NAME: ClassVar[str] = "POSITION_TARGET_LOCAL_NED"
    CRC_EXTRA: ClassVar[int] = 140
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IfffffffffffHB")
    time_boot_ms: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    afx: float
    afy: float
    afz: float
    yaw: float
    yaw_rate: float
    type_mask: int
    coordinate_frame: int


@dataclass(frozen=True, slots=True)
class Statustext(Message):
    """STATUSTEXT; ``id`` and ``chunk_seq`` are MAVLink 2 extensions for long texts."""

    MSG_ID: ClassVar[int] = 253
    NAME: ClassVar[str] = "STATUSTEXT"
    CRC_EXTRA: ClassVar[int] = 83
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<B50sHB")
    severity: int
    text: str
    id: int = 0
    chunk_seq: int = 0

    @classmethod
    def from_payload(cls, payload: bytes) -> "Statustext":
        s = cls._STRUCT
        payload = (payload + bytes(s.size))[: s.size] if len(payload) != s.size else payload
        severity, text, ident, chunk = s.unpack(payload)
        return cls(severity, _cstr(text), ident, chunk)

    def to_payload(self) -> bytes:
        return self._STRUCT.pack(self.severity, _cbytes(self.text, 50, "text"), self.id, self.chunk_seq)


AnyMessage = Union[
    Heartbeat, SystemTime, ParamValue, Attitude, LocalPositionNed, CommandAck,
    SetPositionTargetLocalNed, PositionTargetLocalNed, Statustext,
]

#: msgid -> decoded message class.
DECODERS: dict[int, type] = {
    cls.MSG_ID: cls
    for cls in (Heartbeat, SystemTime, ParamValue, Attitude, LocalPositionNed, CommandAck,
                SetPositionTargetLocalNed, PositionTargetLocalNed, Statustext)
}


def decode_payload(msgid: int, payload: bytes) -> Optional[AnyMessage]:
    """Decode a bare payload, or None if ``msgid`` is not one the guard decodes."""
    cls = DECODERS.get(msgid)
    return None if cls is None else cls.from_payload(payload)


def decode(frame: Frame) -> Optional[AnyMessage]:
    """Decode ``frame`` if its msgid is one the guard needs, else None.

    A frame whose CRC was not checked during splitting (a custom CRC_EXTRA table
    without this msgid) is checked here against the decoder's own CRC_EXTRA;
    ``RemoteProtocolError`` if it is bad.  Frames from ``split`` with the default
    table are already verified.
    """
    cls = DECODERS.get(frame.msgid)
    if cls is None:
        return None
    if frame.crc_status is not CrcStatus.OK and not frame.check_crc(cls.CRC_EXTRA):
        raise RemoteProtocolError(f"bad CRC on {cls.NAME} frame {frame!r}")
    return cls.from_payload(frame.payload)
