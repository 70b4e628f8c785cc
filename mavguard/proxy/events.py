"""The typed events the guard handles: what a datagram brought, decoded once.

The forwarding loop (live) and the replay's reader (``replay/reader.py``) both
produce these; ``Guard.process`` takes them in arrival order.  A setpoint is decoded
and interpreted once, by whoever needs it first (the compensate stage on the hot
path when it rewrites, else the guard), and every stage reads the same record.

* ``GcsDatagram``: one datagram from the GCS -- its items (for the recorder), and a
  ``Setpoint`` for each SET_POSITION_TARGET_LOCAL_NED or SET_POSITION_TARGET_GLOBAL_INT
  frame in it (``SETPOINT_IDS``), carrying what was sent in its place when the
  compensate stage rewrote it.  Offset, body and global forms are interpreted with the
  vehicle's pose and origin at arrival (``autopilot.SetpointContext``), given by the
  first to interpret it and kept with it (``ctx``).
* ``VehicleDatagram``: one datagram from the vehicle -- its items, and ``telemetry``:
  the decoded frames of the ids the guard reads (``Guard.VEHICLE_INTEREST``), which
  the guard fills from the items live and the reader fills directly in a replay.
* ``GuardSetpoint`` (replay only): a corrected setpoint the live guard sent itself
  (a refresh), in force at the vehicle from its stamp on.
"""

from __future__ import annotations

from typing import Optional

from mavguard.protocol.errors import ProtocolError
from mavguard.protocol.frames import Frame, split
from mavguard.protocol.globalpos import SetPositionTargetGlobalInt, decode_global
from mavguard.protocol.messages import SetPositionTargetLocalNed, decode

from .autopilot import Interpretation, interpret

__all__ = ["Setpoint", "GcsDatagram", "VehicleDatagram", "Telemetry", "GuardSetpoint", "MSG_SETPOINT",
           "MSG_SETPOINT_GLOBAL", "SETPOINT_IDS", "decode_setpoint", "gcs_datagram", "vehicle_datagram"]

MSG_SETPOINT = SetPositionTargetLocalNed.MSG_ID
MSG_SETPOINT_GLOBAL = SetPositionTargetGlobalInt.MSG_ID
#: the setpoint messages the guard reads from the GCS
SETPOINT_IDS = frozenset((MSG_SETPOINT, MSG_SETPOINT_GLOBAL))
_UNSET = object()


class Setpoint:
    """A GCS setpoint frame, its decoded message and its interpretation, each made once.

    ``new``: the frame sent to the vehicle instead (None: sent as received).  ``signed``:
    the GCS signed it.  ``message()`` is None when the frame does not decode.  A reader
    that decoded them already passes ``msg`` (and ``sent``)."""

    __slots__ = ("frame", "signed", "new", "ctx", "_msg", "_sent", "_interp", "_sent_interp")

    def __init__(self, frame: Optional[Frame], msg=_UNSET, signed: Optional[bool] = None,
                 new: Optional[bytes] = None, sent=_UNSET):
        self.frame = frame  # None where the source keeps no frames (a replay): then msg is given
        self.signed = frame.signed if signed is None else signed
        self.new = new
        self.ctx = None  # autopilot.SetpointContext: the vehicle at arrival (relative and global forms)
        self._msg = msg
        self._sent = sent
        self._interp = None
        self._sent_interp = None

    def message(self) -> Optional[SetPositionTargetLocalNed]:
        m = self._msg
        if m is _UNSET:
            try:
                m = decode_setpoint(self.frame)
            except ProtocolError:
                m = None
            self._msg = m
        return m

    def sent(self) -> Optional[SetPositionTargetLocalNed]:
        """What the vehicle was sent: the rewritten frame decoded (as the vehicle and a
        replay read it, float32), or the GCS's own message."""
        s = self._sent
        if s is _UNSET:
            s = self.message()
            if self.new is not None:
                try:
                    s = decode_setpoint(Frame(self.new, 0, len(self.new), self.frame.msgid, self.frame.crc_status))
                except ProtocolError:
                    pass
            self._sent = s
        return s

    def interpreted(self, autopilot: Optional[int], ctx=None):
        """``autopilot.interpret`` of the GCS's message (an ``Interpretation``), made once:
        the first caller's ``ctx`` (the vehicle at arrival) is the one kept."""
        if ctx is not None and self.ctx is None:
            self.ctx = ctx
        it = self._interp
        if it is None or it[0] != autopilot:
            it = self._interp = (autopilot, _interpret(self.message(), autopilot, self.ctx))
        return it[1]

    def interpretation(self, autopilot: Optional[int], ctx=None) -> tuple:
        """``interpret_setpoint`` of the GCS's message for this autopilot: (Reference or None, why)."""
        it = self.interpreted(autopilot, ctx)
        return it.ref, it.why

    def sent_interpretation(self, autopilot: Optional[int], ctx=None) -> tuple:
        """The same for what the vehicle was sent (the GCS's when not rewritten), in the
        same context: a rewrite keeps the GCS's frame and anchor."""
        if self.new is None:
            return self.interpretation(autopilot, ctx)
        if ctx is not None and self.ctx is None:
            self.ctx = ctx
        it = self._sent_interp
        if it is None or it[0] != autopilot:
            it = self._sent_interp = (autopilot, _interpret(self.sent(), autopilot, self.ctx))
        return it[1].ref, it[1].why


def decode_setpoint(frame: Frame):
    """A SET_POSITION_TARGET_LOCAL_NED or _GLOBAL_INT frame decoded (``SETPOINT_IDS``)."""
    return decode_global(frame) if frame.msgid == MSG_SETPOINT_GLOBAL else decode(frame)


def _interpret(msg, autopilot: Optional[int], ctx=None) -> Interpretation:
    return Interpretation(None, "undecodable") if msg is None else interpret(msg, autopilot, ctx)


class GcsDatagram:
    __slots__ = ("wall", "t_ns", "items", "setpoints")

    def __init__(self, wall: float, t_ns: int, items: Optional[list], setpoints: list):
        self.wall = wall
        self.t_ns = t_ns
        self.items = items  # None: not kept (a replay)
        self.setpoints = setpoints


class Telemetry:
    """One decoded frame from the vehicle side.  ``frame`` (for the signature check) is
    None where the source keeps no frames (a replay: it has no key)."""

    __slots__ = ("msgid", "sysid", "compid", "msg", "frame")

    def __init__(self, msgid: int, sysid: int, compid: int, msg, frame: Optional[Frame] = None):
        self.msgid = msgid
        self.sysid = sysid
        self.compid = compid
        self.msg = msg
        self.frame = frame


class VehicleDatagram:
    __slots__ = ("wall", "t_ns", "items", "telemetry")

    def __init__(self, wall: float, t_ns: int, items: Optional[list], telemetry: Optional[list] = None):
        self.wall = wall
        self.t_ns = t_ns
        self.items = items
        self.telemetry = telemetry  # None: the guard decodes it from the items


class GuardSetpoint:
    __slots__ = ("wall", "t_ns", "msg")

    def __init__(self, wall: float, t_ns: int, msg: SetPositionTargetLocalNed):
        self.wall = wall
        self.t_ns = t_ns
        self.msg = msg


def gcs_datagram(data: bytes, wall: float, t_ns: int, replaced: Optional[dict] = None) -> GcsDatagram:
    """A GCS datagram's event from its bytes (``replaced``: frame index -> the bytes sent
    instead); the loop builds the same record on the hot path."""
    items = split(data)
    sps = []
    for i, it in enumerate(items):
        if type(it) is Frame and it.msgid in SETPOINT_IDS:
            sps.append(Setpoint(it, new=None if replaced is None else replaced.get(i)))
    return GcsDatagram(wall, t_ns, items, sps)


def vehicle_datagram(data: bytes, wall: float, t_ns: int) -> VehicleDatagram:
    return VehicleDatagram(wall, t_ns, split(data))
