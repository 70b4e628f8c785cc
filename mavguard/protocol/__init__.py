"""Sans-I/O MAVLink for mavguard: bytes in, frames and decoded messages out.

No sockets, no asyncio: the proxy feeds datagrams in and sends the bytes this
layer returns.  Modules:

- ``frames``:   split a datagram into frames and garbage, header peek, CRC, join, build
- ``messages``: struct decoders of the few messages the guard reads
- ``setpoint``: type_mask / frame semantics, ``replace_setpoint``
- ``signing``:  MAVLink 2 signing, verification, replay protection
- ``build``:    frames the guard sends itself (STATUSTEXT, commands)
- ``errors``:   ``RemoteProtocolError`` (peer's fault), ``LocalProtocolError`` (ours)

Typical use on one datagram from the GCS::

    items = split(datagram)
    for item in items:
        if type(item) is Frame and item.msgid == SetPositionTargetLocalNed.MSG_ID:
            sp = decode(item)                       # SetPositionTargetLocalNed
            new = replace_setpoint(item, position=corrected)
            datagram = join(items, {item: new})
"""

from .build import (
    MAV_SEVERITY,
    command_long,
    encode_message,
    request_data_stream,
    set_message_interval,
    statustext_messages,
)
from .crc import CRC_EXTRA, crc_extra_table
from .errors import LocalProtocolError, ProtocolError, RemoteProtocolError, SigningKeyRequired
from .frames import (
    CrcStatus,
    Frame,
    Garbage,
    GarbageReason,
    build_frame,
    frames,
    join,
    parse_frame,
    split,
    truncate_payload,
)
from .messages import (
    DECODERS,
    Attitude,
    CommandAck,
    Heartbeat,
    LocalPositionNed,
    Message,
    ParamValue,
    PositionTargetLocalNed,
    SetPositionTargetLocalNed,
    Statustext,
    SystemTime,
    decode,
    decode_payload,
)
from .setpoint import CoordinateFrame, SetpointContent, TypeMask, replace_setpoint, setpoint_content
from .signing import (
    ONE_MINUTE,
    Signer,
    Verdict,
    Verifier,
    mavlink_timestamp,
    sign_frame,
    signature_valid,
)

__all__ = [
    "MAV_SEVERITY", "command_long", "encode_message", "request_data_stream",
    "set_message_interval", "statustext_messages",
    "CRC_EXTRA", "crc_extra_table",
    "LocalProtocolError", "ProtocolError", "RemoteProtocolError", "SigningKeyRequired",
    "CrcStatus", "Frame", "Garbage", "GarbageReason", "build_frame", "frames", "join",
    "parse_frame", "split", "truncate_payload",
    "DECODERS", "Attitude", "CommandAck", "Heartbeat", "LocalPositionNed", "Message",
    "ParamValue", "PositionTargetLocalNed", "SetPositionTargetLocalNed", "Statustext",
    "SystemTime", "decode", "decode_payload",
    "CoordinateFrame", "SetpointContent", "TypeMask", "replace_setpoint", "setpoint_content",
    "ONE_MINUTE", "Signer", "Verdict", "Verifier", "mavlink_timestamp", "sign_frame",
    "signature_valid",
]
