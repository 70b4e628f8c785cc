"""Frames the guard itself sends: STATUSTEXT alerts, stream-rate requests, commands.

These are rare (not the forwarding hot path), so they use pymavlink's generated
message classes for the payload and ``frames.build_frame`` for the framing, with
the sysid / compid / seq the caller chose (the proxy owns its own sequence
counter) and optional signing.
"""

from __future__ import annotations

from typing import Optional, Sequence

from pymavlink.dialects.v20 import ardupilotmega as _dialect

from .errors import LocalProtocolError
from .frames import build_frame
from .signing import Signer

__all__ = [
    "MAV_SEVERITY",
    "MAV_CMD_SET_MESSAGE_INTERVAL",
    "encode_message",
    "statustext_messages",
    "command_long",
    "set_message_interval",
    "request_data_stream",
]

#: MAV_SEVERITY names -> values (EMERGENCY 0 ... DEBUG 7).
MAV_SEVERITY = {
    "EMERGENCY": 0, "ALERT": 1, "CRITICAL": 2, "ERROR": 3,
    "WARNING": 4, "NOTICE": 5, "INFO": 6, "DEBUG": 7,
}
MAV_CMD_SET_MESSAGE_INTERVAL = 511

_PACKER = _dialect.MAVLink(None, 0, 0)  # only read by MAVLink_message.pack: unsigned, seq 0


def encode_message(
    msg: "_dialect.MAVLink_message",
    *,
    sysid: int,
    compid: int,
    seq: int,
    version: int = 2,
    signer: Optional[Signer] = None,
) -> bytes:
    """Serialise a pymavlink message object as one frame from (sysid, compid, seq).

    v2 payloads are zero-truncated; v1 payloads are full length (as pymavlink
    sends them).  ``signer`` signs the v2 frame (MAVLink 1 cannot be signed).
    """
    if signer is not None and version != 2:
        raise LocalProtocolError("only MAVLink 2 frames can be signed")
    msgid = type(msg).id  # class attribute: STATUSTEXT has a field called ``id``
    if version == 1 and msgid > 255:
        raise LocalProtocolError(f"{msg.msgname} (msgid {msgid}) cannot be sent in MAVLink 1")
    wire = msg.pack(_PACKER)
    payload = wire[10:-2]
    size = msg.unpacker.size
    if len(payload) < size:
        payload += bytes(size - len(payload))
    out = build_frame(msgid, payload, sysid=sysid, compid=compid, seq=seq, version=version,
                      crc_extra=msg.crc_extra)
    return signer.sign(out, msg.crc_extra) if signer is not None else out


def statustext_messages(text: str, severity: int = 4, chunk_id: int = 1) -> list:
    """STATUSTEXT message(s) for ``text`` (UTF-8, 50 bytes per message).

    Spec (STATUSTEXT): a text longer than 50 bytes is sent in chunks sharing a
    non-zero ``id`` with ``chunk_seq`` 0, 1, ...; a chunk shorter than 50 bytes
    (NUL-terminated) ends the text, so a text whose last chunk fills 50 bytes is
    followed by an empty chunk.  Characters are never split across chunks.
    """
    if not 0 <= severity <= 7:
        raise LocalProtocolError(f"MAV_SEVERITY {severity} out of range 0..7")
    raw = text.encode("utf-8")
    if len(raw) <= 50:
        return [_dialect.MAVLink_statustext_message(severity, raw, 0, 0)]
    if not 1 <= chunk_id <= 0xFFFF:
        raise LocalProtocolError("a chunked STATUSTEXT needs an id in 1..65535")
    chunks: list[bytes] = []
    current = b""
    for ch in text:
        b = ch.encode("utf-8")
        if len(current) + len(b) > 50:
            chunks.append(current)
            current = b""
        current += b
    chunks.append(current)
    if len(chunks[-1]) == 50:
        chunks.append(b"")
    if len(chunks) > 256:
        raise LocalProtocolError("text too long for 256 STATUSTEXT chunks")
    return [_dialect.MAVLink_statustext_message(severity, c, chunk_id, i) for i, c in enumerate(chunks)]


def command_long(
    target_system: int,
    target_component: int,
    command: int,
    params: Sequence[float] = (),
    confirmation: int = 0,
):
    """COMMAND_LONG with up to seven params (missing ones are 0)."""
    p = [float(v) for v in params] + [0.0] * (7 - len(params))
    if len(p) != 7:
        raise LocalProtocolError("COMMAND_LONG has seven params")
    return _dialect.MAVLink_command_long_message(target_system, target_component, command, confirmation, *p)


def set_message_interval(target_system: int, target_component: int, message_id: int, interval_us: int):
    """MAV_CMD_SET_MESSAGE_INTERVAL as COMMAND_LONG (interval -1 disables, 0 default)."""
    return command_long(target_system, target_component, MAV_CMD_SET_MESSAGE_INTERVAL,
                        (message_id, interval_us))


def request_data_stream(target_system: int, target_component: int, stream_id: int, rate_hz: int,
                        start: bool = True):
    """REQUEST_DATA_STREAM (ArduPilot's stream rates; PX4 uses SET_MESSAGE_INTERVAL)."""
    return _dialect.MAVLink_request_data_stream_message(
        target_system, target_component, stream_id, rate_hz, 1 if start else 0)
