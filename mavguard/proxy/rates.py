"""A GCS's rate requests, merged with the guard's needs on their way to the vehicle.

The estimator needs LOCAL_POSITION_NED (and ATTITUDE) at the telemetry rate; a ground
station asks for the rates *it* wants, with the same requests the guard uses, and both
autopilots let the last request win (PX4 mavlink_receiver.cpp
``MavlinkReceiver::set_message_interval``; ArduPilot GCS_Common.cpp
``GCS_MAVLINK::handle_request_data_stream`` -> ``initialise_message_intervals_for_stream``
and ``GCS_MAVLINK::set_message_interval``).  MAVProxy asks for MAV_DATA_STREAM_ALL at its
``streamrate`` (4 Hz) every 15 s; a GCS that wants the position at 2 Hz would take the
guard's 50 Hz away.

So the guard's one rewrite of a forwarded frame besides the setpoints: a GCS request
that would lower a stream the guard depends on is forwarded asking for the guard's rate
instead -- the higher of the two.  The GCS still gets every frame the vehicle sends,
so it gets at least what it asked for.  What is rewritten (``RateMerger``, on the hot
path; the decisions are ``merge``'s):

* MAV_CMD_SET_MESSAGE_INTERVAL (COMMAND_LONG or COMMAND_INT) for LOCAL_POSITION_NED
  or ATTITUDE at a longer interval than the guard's, or stopping it (< 0; ArduPilot: -1)
  or asking for the default (0): param2 becomes the guard's interval.
* REQUEST_DATA_STREAM to an ArduPilot (PX4 ignores it): POSITION (or EXTRA1) below the
  guard's rate, or stopped: rate and start_stop become the guard's.  MAV_DATA_STREAM_ALL
  below it is forwarded as it is and followed, in the same datagram, by POSITION and
  EXTRA1 at the guard's rate (all groups at 50 Hz would flood a radio link).

A request at or above the guard's rate passes untouched, and the guard remembers it:
when it asks again (after a reboot of the autopilot, or when the rate it measures
drops) it asks for the higher of the two (``TelemetryStage``).  Requests to another
component, to a vehicle the guard has not heard, or with a bad CRC pass untouched.
A signed request is re-signed with the guard's key (its link id and timestamp kept,
after its signature verifies); without a key it passes untouched and is counted as
refused.  Each rewrite is counted per vehicle (the summary's and ``/guard/status``'s
``gcs_rate_requests_*``), the first one of a vehicle is logged (``gcs_rate_merged``).
"""

from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass
from typing import Optional

from mavguard.protocol.frames import IFLAG_SIGNED, MAGIC_V1, MAGIC_V2, CrcStatus, Frame, build_frame, join, split
from mavguard.protocol.crc import CRC_EXTRA
from mavguard.protocol.signing import sign_frame, signature_valid

from .autopilot import AUTOPILOT_ARDUPILOT
from .linksec import GatedLink

__all__ = ["RateMerger", "RateLink", "RateRequest", "parse_request", "effective_rate", "RATE_IDS",
           "STREAM_ALL", "STREAM_POSITION", "STREAM_EXTRA1"]

MSG_REQUEST_DATA_STREAM = 66
MSG_COMMAND_INT = 75
MSG_COMMAND_LONG = 76
RATE_IDS = frozenset((MSG_REQUEST_DATA_STREAM, MSG_COMMAND_INT, MSG_COMMAND_LONG))
_LOW_IDS = RATE_IDS  # all below 256: the low byte of a v2 id, the id of a v1 one
MAV_CMD_SET_MESSAGE_INTERVAL = 511
STREAM_ALL = 0
STREAM_POSITION = 6
STREAM_EXTRA1 = 10

_RDS = struct.Struct("<HBBBB")  # req_message_rate, target_system, target_component, req_stream_id, start_stop
_CMD_LONG = struct.Struct("<7fHBBB")  # param1..7, command, target_system, target_component, confirmation
_CMD_INT = struct.Struct("<4fiifHBBBBB")  # param1..4, x, y, z, command, target_*, frame, current, autocontinue
_F32 = struct.Struct("<f")
_OFF_PARAM2 = 4  # both commands: param2 right after param1


@dataclass(frozen=True)
class RateRequest:
    """A rate request read from a GCS frame: ``kind`` "stream" (REQUEST_DATA_STREAM) or
    "interval" (MAV_CMD_SET_MESSAGE_INTERVAL)."""
    kind: str
    target_system: int
    target_component: int
    stream_id: int = 0
    rate_hz: int = 0
    start_stop: int = 0
    message_id: int = 0
    interval_us: float = 0.0


def _padded(frame: Frame, size: int) -> bytearray:
    p = bytearray(frame.payload)
    if len(p) < size:
        p.extend(bytes(size - len(p)))
    return p


def parse_request(frame: Frame) -> Optional[RateRequest]:
    """The rate request ``frame`` carries, or None (another message or command)."""
    mid = frame.msgid
    if mid == MSG_REQUEST_DATA_STREAM:
        rate, ts, tc, sid, ss = _RDS.unpack_from(_padded(frame, _RDS.size))
        return RateRequest("stream", ts, tc, stream_id=sid, rate_hz=rate, start_stop=ss)
    if mid == MSG_COMMAND_LONG:
        f = _CMD_LONG.unpack_from(_padded(frame, _CMD_LONG.size))
        cmd, ts, tc, p1, p2 = f[7], f[8], f[9], f[0], f[1]
    elif mid == MSG_COMMAND_INT:
        f = _CMD_INT.unpack_from(_padded(frame, _CMD_INT.size))
        cmd, ts, tc, p1, p2 = f[7], f[8], f[9], f[0], f[1]
    else:
        return None
    if cmd != MAV_CMD_SET_MESSAGE_INTERVAL or not (math.isfinite(p1) and math.isfinite(p2)):
        return None
    return RateRequest("interval", ts, tc, message_id=int(round(p1)), interval_us=p2)


def effective_rate(autopilot: Optional[int], interval_us: float) -> Optional[float]:
    """The rate (Hz) a SET_MESSAGE_INTERVAL with ``interval_us`` sets; None: the default rate.

    ArduPilot (GCS_MAVLINK::set_message_interval, param2 as int32): 0 default, -1 stop,
    below 1000 us 1 ms, above 60 s 60 s, else interval_us / 1000 ms (integer).  PX4
    (MavlinkReceiver::set_message_interval): below -1e-5 stop, above 1e-5 1e6 / interval,
    else the default."""
    if autopilot == AUTOPILOT_ARDUPILOT:
        iv = int(interval_us)
        if iv == 0:
            return None
        if iv == -1:
            return 0.0
        ms = 1 if iv < 1000 else 60000 if iv > 60_000_000 else iv // 1000
        return 1000.0 / ms
    if interval_us < -0.00001:
        return 0.0
    if interval_us > 0.00001:
        return 1e6 / interval_us
    return None


def _rebuild(frame: Frame, payload: bytes, key: Optional[bytes]) -> bytes:
    """``frame`` with ``payload``: its header (sysid, compid, seq, version, flags) kept, the
    CRC recomputed, a signed frame re-signed with its own link id and timestamp."""
    crc = CRC_EXTRA[frame.msgid]
    out = build_frame(frame.msgid, payload, sysid=frame.sysid, compid=frame.compid, seq=frame.seq,
                      version=frame.version, incompat_flags=frame.incompat_flags & ~IFLAG_SIGNED,
                      compat_flags=frame.compat_flags, crc_extra=crc)
    if frame.signed:
        out = sign_frame(out, key, frame.link_id, frame.timestamp, crc)
    return out


def with_stream_rate(frame: Frame, rate_hz: int, key: Optional[bytes] = None) -> bytes:
    """The REQUEST_DATA_STREAM ``frame`` asking for ``rate_hz`` (start_stop 1)."""
    p = _padded(frame, _RDS.size)
    _, ts, tc, sid, _ = _RDS.unpack_from(p)
    _RDS.pack_into(p, 0, rate_hz, ts, tc, sid, 1)
    return _rebuild(frame, bytes(p), key)


def stream_request_like(frame: Frame, stream_id: int, rate_hz: int, signer=None) -> bytes:
    """A REQUEST_DATA_STREAM for ``stream_id`` at ``rate_hz`` with ``frame``'s header and
    targets (it follows ``frame`` in its datagram); signed by ``signer`` if ``frame`` is."""
    p = _padded(frame, _RDS.size)
    _, ts, tc, _, _ = _RDS.unpack_from(p)
    out = build_frame(MSG_REQUEST_DATA_STREAM, _RDS.pack(rate_hz, ts, tc, stream_id, 1), sysid=frame.sysid,
                      compid=frame.compid, seq=frame.seq, version=frame.version,
                      incompat_flags=frame.incompat_flags & ~IFLAG_SIGNED, compat_flags=frame.compat_flags)
    if frame.signed:
        out = signer.sign(out, CRC_EXTRA[MSG_REQUEST_DATA_STREAM])
    return out


def with_interval(frame: Frame, interval_us: float, key: Optional[bytes] = None) -> bytes:
    """The SET_MESSAGE_INTERVAL ``frame`` (COMMAND_LONG or COMMAND_INT) with param2 ``interval_us``."""
    size = _CMD_LONG.size if frame.msgid == MSG_COMMAND_LONG else _CMD_INT.size
    p = _padded(frame, size)
    _F32.pack_into(p, _OFF_PARAM2, float(interval_us))
    return _rebuild(frame, bytes(p), key)


def msgids(data: bytes) -> Optional[list]:
    """The message ids of a datagram's frames, walking the headers only; None when the
    datagram is not a clean run of frames (``split`` then decides)."""
    ids = []
    i, n = 0, len(data)
    while i < n:
        b = data[i]
        if b == MAGIC_V2:
            if i + 10 > n:
                return None
            ids.append(data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16)
            i += 12 + data[i + 1] + (13 if data[i + 2] & IFLAG_SIGNED else 0)
        elif b == MAGIC_V1:
            if i + 6 > n:
                return None
            ids.append(data[i + 5])
            i += 8 + data[i + 1]
        else:
            return None
    return ids if i == n else None


class RateMerger:
    """The hot path's half: ``admit(data) -> bytes`` (the datagram itself when nothing
    changes).  ``telemetry`` is the ``TelemetryStage`` (the needs and, per vehicle, what
    the GCS asked for); its guard gives the vehicles and the signing key."""

    def __init__(self, telemetry):
        self.telemetry = telemetry
        self.notices: deque = deque()  # (kind, sysid, detail): logged by the telemetry stage

    def admit(self, data: bytes) -> bytes:
        # the hot path's fast case: walk the headers, pass a datagram without a rate request
        i, n = 0, len(data)
        while i < n:
            b = data[i]
            if b == 0xFD and i + 10 <= n:
                if data[i + 7] in _LOW_IDS and not data[i + 8] and not data[i + 9]:
                    break
                i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
            elif b == 0xFE and i + 6 <= n:
                if data[i + 5] in _LOW_IDS:
                    break
                i += 8 + data[i + 1]
            else:
                break  # not a clean run of frames: split decides
        else:
            if i == n:
                return data
        if not self.telemetry.guard.vehicles:
            return data
        items = split(data)
        repl = None
        for it in items:
            if type(it) is Frame and it.msgid in RATE_IDS and it.crc_status is CrcStatus.OK:
                try:
                    new = self._frame(it)
                except Exception as exc:  # noqa: BLE001 - a bug here must never stop the frame
                    self.notices.append(("error", None, f"{type(exc).__name__}: {exc}"))
                    new = None
                if new is not None:
                    if repl is None:
                        repl = {}
                    repl[it] = new
        return data if repl is None else join(items, repl)

    def _targets(self, req: RateRequest) -> list:
        out = []
        for v in self.telemetry.guard.vehicles.values():
            if v.autopilot is None or req.target_system not in (0, v.sysid):
                continue
            if req.target_component not in (0, v.compid if v.compid is not None else 1):
                continue
            out.append(v)
        return out

    def _frame(self, f: Frame) -> Optional[bytes]:
        req = parse_request(f)
        if req is None:
            return None
        vs = self._targets(req)
        if req.kind == "stream":
            vs = [v for v in vs if v.autopilot == AUTOPILOT_ARDUPILOT]  # PX4 ignores the message
        if not vs:
            return None
        tel = self.telemetry
        decision = tel.merge(vs, req)
        if decision is None:
            return None
        key = tel.guard.opts.signing_key
        why = None
        if f.signed and key is None:
            why = "the request is signed and the guard has no signing key"
        elif f.signed and not signature_valid(f, key):
            why = "the request's signature does not verify with the guard's key"
        if why is not None:
            tel.counted(vs, "refused", req, why)
            return None
        if req.kind == "interval":
            new = with_interval(f, decision, key)
            detail = f"SET_MESSAGE_INTERVAL {req.message_id} {req.interval_us:g} us -> {decision} us"
        elif req.stream_id == STREAM_ALL:
            signer = tel.guard.signer_vehicle
            new = f.raw + b"".join(stream_request_like(f, sid, decision, signer) for sid in tel.streams())
            detail = (f"REQUEST_DATA_STREAM ALL at {req.rate_hz if req.start_stop else 0} Hz, then "
                      f"{tel.streams()} at {decision} Hz")
        else:
            new = with_stream_rate(f, decision, key)
            detail = (f"REQUEST_DATA_STREAM {req.stream_id} at {req.rate_hz if req.start_stop else 0} Hz "
                      f"-> {decision} Hz")
        tel.counted(vs, "rewritten", req, detail)
        return new


# The GCS link with its datagrams through ``RateMerger.admit`` first, so that what the
# forwarding loop reads, forwards, queues and records is the merged request: the signing
# gates' transport wrapper, with a gate that rewrites and never drops.
RateLink = GatedLink
