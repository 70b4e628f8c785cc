"""The link policy: who may command the vehicle, what may pass, how fast.

Every datagram either link receives passes a gate here before the forwarding loop sees
it, so what a gate drops is never forwarded, queued for the stages, estimated on or
recorded (``PolicyLink`` wraps the transport; the loop uses it as the transport).

GCS side (``GcsPolicy``), in this order, per frame:

1. **Peer.**  The trusted GCS is the address named by ``[link] gcs_address``
   ("HOST:PORT", or "HOST": any port of that host), else the first address a datagram
   comes from; with ``gcs_sysid`` / ``gcs_compid`` only frames of that source are the
   GCS's (and a peer becomes trusted only by sending one).  Frames from anyone else are
   dropped (``others = "drop"``: nothing of theirs reaches the vehicle, nothing is sent
   to them; ``"read-only"``: the same, but they get the telemetry; ``"forward"``: their
   frames reach the vehicle unless safety-critical or of an id the guard does not know).
   A safety-critical frame (``SAFETY_CRITICAL``) from anyone but the trusted GCS raises
   an alert naming the peer.  Re-trust: a GCS restarted on a new port is trusted once
   the old address has been silent ``retrust_after`` seconds, never while it is alive.
2. **Filters** (``[filter]``, mavlink-router's keys): the vehicle as a mavlink-router
   endpoint, "Out" = towards the vehicle (``filters.FilterSet``).
3. **Envelope** (``envelope.SetpointEnvelope``): a setpoint outside it is dropped.
4. **Rate** (``[link] rate_limit``, ``rate_burst``): a token bucket per peer, in bytes
   towards the vehicle; frames beyond it are dropped.

Vehicle side (``VehiclePolicy``): datagrams from any address but the vehicle's are
dropped (``vehicle_address``, else the udpout target, else the first sender of a udpin
link; re-trusted as above); with ``vehicle_sysid`` frames of other systems are dropped;
then the "In" filters.  The guard's own frames (STATUSTEXT, rate requests, corrections)
are not filtered: its options govern them, and a correction refused here would be one
the estimator believes was sent.

Every drop is counted by reason and peer (``Ledger``); ``PolicyStage`` turns the
ledger into events (the first drop of each kind at once, repeats summarised once a
second), adds ``"link"`` to the status document and reports envelope counts per vehicle.
"""

from __future__ import annotations

import socket
import struct
from collections import deque
from typing import Callable, Optional

from pymavlink.dialects.v20 import ardupilotmega as _M

from mavguard.config import LINK_OTHERS as OTHERS
from mavguard.config import EnvelopeSection
from mavguard.protocol.crc import CRC_EXTRA
from mavguard.protocol.frames import Frame, split

from .clock import now as clock_now
from .envelope import ENVELOPE_IDS, MSG_LOCAL_NED, ClippingCompensation, SetpointEnvelope
from .filters import FilterSet

__all__ = ["SAFETY_CRITICAL", "OTHERS", "PeerTrust", "Ledger", "GcsPolicy", "VehiclePolicy", "PolicyLink",
           "PolicyStage", "parse_peer", "peer_name", "install"]

# What a peer other than the trusted GCS may never send to the vehicle: whatever flies
# it, changes how it flies, what it believes or what it will do (ids from pymavlink's
# dialect).  The brief's list first, then what equally moves or reconfigures a vehicle.
_CRITICAL_NAMES = (
    "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET",
    "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET", "PARAM_EXT_SET",
    "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
    "MISSION_WRITE_PARTIAL_LIST", "SETUP_SIGNING", "FILE_TRANSFER_PROTOCOL",
    "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE", "SET_ACTUATOR_CONTROL_TARGET", "SET_GPS_GLOBAL_ORIGIN",
    "SET_HOME_POSITION", "GPS_INJECT_DATA", "GPS_RTCM_DATA", "LOG_ERASE", "FENCE_POINT", "RALLY_POINT",
)
SAFETY_CRITICAL: dict = {getattr(_M, "MAVLINK_MSG_ID_" + n): n for n in _CRITICAL_NAMES
                         if hasattr(_M, "MAVLINK_MSG_ID_" + n)}
_COMMAND_IDS = frozenset((_M.MAVLINK_MSG_ID_COMMAND_LONG, _M.MAVLINK_MSG_ID_COMMAND_INT))
_CMD = struct.Struct("<7fH")  # COMMAND_LONG and COMMAND_INT: 28 bytes of params, then the command
MAX_TRACKED = 256  # distinct (reason, peer, message) keys alerted on; beyond, folded into "*"

Address = tuple


def message_name(msgid: int) -> str:
    cls = _M.mavlink_map.get(msgid)
    return cls.msgname if cls is not None else f"msgid {msgid}"


def peer_name(addr) -> str:
    if addr is None:
        return "-"
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"{addr[0]}:{addr[1]}"
    return str(addr)


def parse_peer(text: str, what: str) -> Optional[tuple]:
    """"HOST:PORT" or "HOST" -> (ip, port or None); "" -> None.  ``ValueError`` with a
    one-line message for a bad one."""
    if not text:
        return None
    host, sep, port_s = text.rpartition(":")
    if not sep:
        host, port = text, None
    else:
        try:
            port = int(port_s)
        except ValueError:
            raise ValueError(f"{what} {text!r}: port {port_s!r} is not a number") from None
        if not 1 <= port <= 65535:
            raise ValueError(f"{what} {text!r}: port must be 1..65535")
    try:
        ip = socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
    except (socket.gaierror, IndexError):
        raise ValueError(f"{what} {text!r}: cannot resolve host {host!r}") from None
    return (ip, port)


def _kind(frame: Frame) -> str:
    """The alert key of a safety-critical frame: its message, and a command's MAV_CMD."""
    name = SAFETY_CRITICAL[frame.msgid]
    if frame.msgid in _COMMAND_IDS:
        p = frame.payload
        cmd = (p[28] | p[29] << 8) if len(p) >= 30 else (p[28] if len(p) == 29 else 0)
        entry = _M.enums["MAV_CMD"].get(cmd)
        return f"{name} {entry.name if entry is not None else cmd}"
    return name


def command_detail(frame: Frame) -> str:
    """``MAV_CMD_COMPONENT_ARM_DISARM (400) p1=0 p2=21196`` for a COMMAND_LONG / _INT."""
    p = frame.payload
    p = p + bytes(max(0, _CMD.size - len(p)))
    vals = _CMD.unpack(p[:_CMD.size])
    cmd = vals[7]
    entry = _M.enums.get("MAV_CMD", {}).get(cmd)
    name = entry.name if entry is not None else "MAV_CMD"
    extra = ""
    if cmd == _M.MAV_CMD_COMPONENT_ARM_DISARM:
        extra = (" disarm" if vals[0] == 0 else " arm") + (", forced" if vals[1] in (21196, 2989) else "")
    return f"{name} ({cmd}) p1={vals[0]:g} p2={vals[1]:g}{extra}"


def frame_detail(frame: Frame) -> str:
    """What a dropped frame asked for, in a few words (off the hot path)."""
    mid = frame.msgid
    name = message_name(mid)
    try:
        if mid in _COMMAND_IDS:
            return f"{name} {command_detail(frame)}"
        if mid == _M.MAVLINK_MSG_ID_PARAM_SET:
            pid = frame.payload[6:22].split(b"\0", 1)[0].decode("ascii", "replace")
            return f"{name} {pid}"
        if mid == _M.MAVLINK_MSG_ID_SET_MODE:
            p = frame.payload + bytes(6)
            custom, _, base = struct.unpack("<IBB", p[:6])
            return f"{name} base_mode {base} custom_mode {custom}"
        if mid == MSG_LOCAL_NED:
            from .envelope import local_ned_fields

            f = local_ned_fields(frame)
            return f"{name} ({f[1]:.6g}, {f[2]:.6g}, {f[3]:.6g}) frame {f[15]} mask {f[12]}"
    except (struct.error, ValueError, IndexError):
        pass
    return name


class PeerTrust:
    """Which address is the trusted peer of one side, and when it may change.

    ``fixed``: the only address there is (a udpout link's peer).  ``pattern``: (ip, port
    or None) the trusted peer must match.  ``retrust_after``: wall seconds of silence
    of the trusted peer after which another (matching) one may take its place; 0 never.
    ``changes`` collects (kind, old, new, wall) for the stage to report."""

    def __init__(self, pattern: Optional[tuple] = None, retrust_after: float = 10.0,
                 fixed: Optional[Address] = None):
        self.pattern = pattern
        self.retrust_after = retrust_after
        self.addr: Optional[Address] = fixed
        self.fixed = fixed is not None
        self.last: Optional[float] = None
        self.since: Optional[float] = None
        self.changes: deque = deque(maxlen=64)

    def matches(self, addr) -> bool:
        p = self.pattern
        if p is None:
            return True
        if not isinstance(addr, tuple) or len(addr) < 2:
            return False
        return addr[0] == p[0] and (p[1] is None or addr[1] == p[1])

    def seen(self, addr, now: float) -> bool:
        """True if ``addr`` is the trusted peer (its last-seen time is updated)."""
        if addr == self.addr:
            self.last = now
            return True
        return False

    def may_take(self, addr, now: float) -> bool:
        """Could ``addr`` become the trusted peer now?"""
        if self.fixed or not self.matches(addr):
            return False
        if self.addr is None:
            return True
        return (self.retrust_after > 0 and self.last is not None
                and now - self.last >= self.retrust_after)

    def take(self, addr, now: float) -> None:
        old = self.addr
        self.addr, self.last, self.since = addr, now, now
        self.changes.append(("trusted" if old is None else "retrusted", old, addr, now))

    def describe(self) -> dict:
        return {"trusted": peer_name(self.addr), "since": self.since, "last_seen": self.last,
                "address_rule": None if self.pattern is None else
                (self.pattern[0] if self.pattern[1] is None else peer_name(self.pattern)),
                "retrust_after": self.retrust_after}


class Ledger:
    """Drop counts by reason and peer (and by message), written on the hot path, read
    by the stage.  ``first`` holds, for each new (reason, peer, kind) key, the frame
    bytes and detail of its first drop (an alert goes out for it at once)."""

    def __init__(self):
        self.counts: dict = {}  # (reason, peer) -> frames
        self.keys: dict = {}  # (reason, peer, kind) -> frames
        self.first: deque = deque(maxlen=1024)  # (key, raw frame or None, detail, wall, target)
        self.envelope_by_target: dict = {}  # target_system -> setpoints dropped by the envelope
        self.clipped: dict = {}  # target_system -> compensation setpoints clipped
        self.total = 0

    def drop(self, reason: str, peer: str, kind: str, raw: Optional[bytes], detail: Optional[str],
             wall: float, target: Optional[int] = None) -> None:
        self.total += 1
        ck = (reason, peer)
        self.counts[ck] = self.counts.get(ck, 0) + 1
        key = (reason, peer, kind)
        n = self.keys.get(key)
        if n is None:
            if len(self.keys) >= MAX_TRACKED:
                key = (reason, peer, "*")
                n = self.keys.get(key)
            if n is None:
                self.first.append((key, raw, detail, wall, target))
                n = 0
        self.keys[key] = n + 1

    def document(self) -> dict:
        by_reason: dict = {}
        for (reason, peer), n in list(self.counts.items()):
            by_reason.setdefault(reason, {})[peer] = n
        return {"dropped_total": self.total, "dropped": by_reason}


def _rate_bucket(rate: float, burst: float):
    state = [burst, None]

    def take(n: int, now: float) -> bool:
        tokens, t = state
        if t is not None:
            tokens = min(burst, tokens + (now - t) * rate)
        state[1] = now
        if tokens >= n:
            state[0] = tokens - n
            return True
        state[0] = tokens
        return False
    return take


class _Side:
    """What both gates share: the trust, the filters, the ledger, the rate buckets."""

    def __init__(self, trust: PeerTrust, filters: Optional[FilterSet], ledger: Ledger,
                 clock: Callable[[], float]):
        self.trust = trust
        self.filters = filters if filters is not None and filters.active else None
        self.ledger = ledger
        self.clock = clock
        self.peers_seen: dict = {}  # peer name -> datagrams (bounded)

    def _count_peer(self, name: str) -> None:
        ps = self.peers_seen
        if name in ps:
            ps[name] += 1
        elif len(ps) < MAX_TRACKED:
            ps[name] = 1


class GcsPolicy(_Side):
    """The GCS side's gate: ``admit(data, addr) -> bytes | None`` (the bytes to forward)."""

    def __init__(self, trust: PeerTrust, *, sysid: int = 0, compid: int = 0, others: str = "drop",
                 filters: Optional[FilterSet] = None, envelope: Optional[SetpointEnvelope] = None,
                 rate: float = 0.0, burst: float = 0.0, ledger: Optional[Ledger] = None,
                 clock: Callable[[], float] = clock_now):
        if others not in OTHERS:
            raise ValueError(f"others must be one of {', '.join(OTHERS)}")
        super().__init__(trust, filters, ledger or Ledger(), clock)
        self.sysid = sysid
        self.compid = compid
        self.others = others
        self.envelope = envelope if envelope is not None and envelope.enabled else None
        self.rate = rate
        self.burst = burst if burst > 0 else rate
        self._buckets: dict = {}
        #: only the envelope applies to the trusted GCS's frames (the hot path's fast case)
        self._plain = not (sysid or compid or self.filters is not None or rate > 0)

    def _source_ok(self, f: Frame) -> bool:
        return (not self.sysid or f.sysid == self.sysid) and (not self.compid or f.compid == self.compid)

    def _bucket(self, peer: str):
        b = self._buckets.get(peer)
        if b is None:
            if len(self._buckets) >= MAX_TRACKED:
                peer = "*"
                b = self._buckets.get(peer)
            if b is None:
                b = self._buckets[peer] = _rate_bucket(self.rate, self.burst)
        return b

    def admit(self, data: bytes, addr) -> Optional[bytes]:
        now = self.clock()
        trust = self.trust
        trusted = trust.seen(addr, now)
        if trusted and self._plain and data.find(b"\xfd", 1) < 0 and data.find(b"\xfe", 1) < 0:
            # The trusted GCS, nothing but the envelope to apply, and no start marker past the
            # first byte: no frame can begin anywhere but at 0 (for the vehicle's parser either),
            # so its header's msgid says all: pass unless it is a setpoint.
            b0 = data[0] if data else 0
            if b0 == 0xFD:
                mid = data[7] | data[8] << 8 | data[9] << 16 if len(data) >= 10 else -1
            elif b0 == 0xFE:
                mid = data[5] if len(data) >= 6 else -1
            else:
                mid = -1
            if mid not in ENVELOPE_IDS:
                self._count_peer(peer_name(addr))
                return data
        items = split(data)
        src_rule = bool(self.sysid or self.compid)
        if not trusted and trust.may_take(addr, now):
            if not src_rule or any(type(it) is Frame and self._source_ok(it) for it in items):
                trust.take(addr, now)
                trusted = True
        name = peer_name(addr)
        self._count_peer(name)
        ledger = self.ledger
        filters, env = self.filters, self.envelope
        bucket = self._bucket(name) if self.rate > 0 else None
        kept = []
        dropped = False
        for it in items:
            is_frame = type(it) is Frame
            ok_source = trusted and (not src_rule or (is_frame and self._source_ok(it)))
            if not ok_source:
                # not the trusted GCS: a peer of its own, or another source behind the trusted address
                reason = "untrusted_peer" if not trusted else "untrusted_source"
                if not is_frame:  # bytes that are no frame: nobody can say what they are
                    dropped = True
                    ledger.drop(reason, name, "bytes", None, None, now)
                    continue
                mid = it.msgid
                crit = mid in SAFETY_CRITICAL
                if self.others != "forward" or crit or mid not in CRC_EXTRA:
                    dropped = True
                    ledger.drop(reason, name, _kind(it) if crit else message_name(mid), it.raw, None, now,
                                self._target(it) if crit else None)
                    continue
            if is_frame:
                if filters is not None:
                    key = filters.out_reason(it.msgid, it.sysid, it.compid)
                    if key is not None:
                        dropped = True
                        ledger.drop("filter", name, key, None, f"{key}: {message_name(it.msgid)}", now)
                        continue
                if env is not None and it.msgid in ENVELOPE_IDS:
                    why = env.check(it)
                    if why is not None:
                        dropped = True
                        target = self._target(it)
                        ledger.drop("envelope", name, why.field, it.raw, why.text, now, target)
                        t = ledger.envelope_by_target
                        t[target] = t.get(target, 0) + 1
                        continue
            if bucket is not None and not bucket(it.end - it.offset, now):
                dropped = True
                ledger.drop("rate_limit", name, "frames", None, None, now)
                continue
            kept.append(it)
        if not dropped:
            return data
        if not kept:
            return None
        return b"".join(it.raw for it in kept)

    @staticmethod
    def _target(f: Frame) -> Optional[int]:
        """target_system of a setpoint / command frame (None: not known here)."""
        p = f.payload
        mid = f.msgid
        off = {84: 50, 86: 50, 82: 36, 76: 30, 75: 30, 11: 4, 23: 4}.get(mid)
        if off is None:
            return None
        return p[off] if off < len(p) else 0

    def describe(self) -> dict:
        return {**self.trust.describe(), "others": self.others, "gcs_sysid": self.sysid or None,
                "gcs_compid": self.compid or None, "peers_seen": dict(self.peers_seen),
                "rate_limit": self.rate or None, "rate_burst": self.burst or None,
                "filters": None if self.filters is None else self.filters.describe("Out")}


class VehiclePolicy(_Side):
    """The vehicle side's gate: the vehicle's address only, its sysid, the In filters."""

    def __init__(self, trust: PeerTrust, *, sysid: int = 0, filters: Optional[FilterSet] = None,
                 ledger: Optional[Ledger] = None, clock: Callable[[], float] = clock_now):
        super().__init__(trust, filters, ledger or Ledger(), clock)
        self.sysid = sysid

    def admit(self, data: bytes, addr) -> Optional[bytes]:
        now = self.clock()
        trust = self.trust
        if not trust.seen(addr, now):
            if trust.may_take(addr, now):
                trust.take(addr, now)
            else:
                name = peer_name(addr)
                self._count_peer(name)
                self.ledger.drop("untrusted_vehicle_peer", name, "datagram", None, None, now)
                return None
        if self.filters is None and not self.sysid:
            return data
        name = peer_name(addr)
        items = split(data)
        kept = []
        dropped = False
        for it in items:
            if type(it) is Frame:
                if self.sysid and it.sysid != self.sysid:
                    dropped = True
                    self.ledger.drop("vehicle_sysid", name, f"sysid {it.sysid}", None, None, now)
                    continue
                if self.filters is not None:
                    key = self.filters.in_reason(it.msgid, it.sysid, it.compid)
                    if key is not None:
                        dropped = True
                        self.ledger.drop("filter", name, key, None, f"{key}: {message_name(it.msgid)}", now)
                        continue
            kept.append(it)
        if not dropped:
            return data
        return b"".join(it.raw for it in kept) if kept else None

    def describe(self) -> dict:
        return {**self.trust.describe(), "vehicle_sysid": self.sysid or None,
                "filters": None if self.filters is None else self.filters.describe("In")}


def _base(t):
    """The transport under any wrappers (``.inner``)."""
    while "inner" in getattr(t, "__dict__", {}):
        t = t.__dict__["inner"]
    return t


class PolicyLink:
    """A transport whose datagrams pass a policy (``admit(data, addr)``) first, and
    whose sends go only to the trusted peer when ``only_trusted`` (a udpin link:
    otherwise every address that ever sent would get the telemetry)."""

    MAX_DROPS_PER_CALL = 64  # the loop returns to its other descriptors during a flood

    def __init__(self, inner, policy, only_trusted: bool = False):
        self.inner = inner
        self.policy = policy
        base = _base(inner)
        # only a UDP listening socket has many peers to choose from; a stream or serial
        # link sends to what is connected (docs/security.md)
        self._sock = getattr(base, "sock", None) if only_trusted and type(base).__name__ == "UdpIn" else None
        self._base = base

    def __getattr__(self, name):  # url, peers, local_address, endpoint, close ...
        return getattr(self.inner, name)

    def fileno(self) -> int:
        return self.inner.fileno()

    def recv_one(self) -> Optional[bytes]:
        recv, admit = self.inner.recv, self.policy.admit
        for _ in range(self.MAX_DROPS_PER_CALL):
            got = recv(1)
            if not got:
                return None
            data, addr = got[0]
            data = admit(data, addr)
            if data is not None:
                return data
        return None

    def recv(self, limit: int = 64) -> list:
        out = []
        for data, addr in self.inner.recv(limit):
            data = self.policy.admit(data, addr)
            if data is not None:
                out.append((data, addr))
        return out

    def send(self, data: bytes) -> None:
        sock = self._sock
        if sock is None:
            self.inner.send(data)
            return
        b = self._base
        addr = self.policy.trust.addr
        if addr is None:
            b.tx_errors += 1
            return
        try:
            sock.sendto(data, addr)
            b.tx_datagrams += 1
            b.tx_bytes += len(data)
        except OSError:
            b.tx_errors += 1

    def counters(self) -> dict:
        return self.inner.counters()


class PolicyStage:
    """The policy's stage: events from the ledger and the trust changes, the ``"link"``
    part of the status document, envelope figures per vehicle.

    Events: ``link_drop`` (a frame from an untrusted peer or source; CRITICAL with a
    STATUSTEXT for a safety-critical one, naming the peer and what it asked for),
    ``setpoint_rejected`` (the envelope; WARNING, STATUSTEXT, the field), ``rate_limited``,
    ``filtered``, ``vehicle_peer_dropped``, ``gcs_trusted`` / ``gcs_retrusted`` /
    ``vehicle_trusted`` / ``vehicle_retrusted``, ``compensation_clipped``.  The first
    drop of each (reason, peer, kind) goes out at once; repeats are summed into one
    event per key every ``interval`` wall seconds."""

    def __init__(self, gcs: GcsPolicy, vehicle: VehiclePolicy, interval: float = 1.0,
                 vehicle_link=None, envelope: Optional[SetpointEnvelope] = None):
        if envelope is None:
            envelope = gcs.envelope if gcs.envelope is not None else SetpointEnvelope(EnvelopeSection(enabled=False))
        self.gcs = gcs
        self.vehicle = vehicle
        self.ledger = gcs.ledger
        self.interval = interval
        self.vehicle_link = vehicle_link
        self.envelope = envelope
        self.guard = None
        self._reported: dict = {}  # key -> (count reported, wall)
        self._foreign = 0
        self._clips: deque = deque(maxlen=1024)
        self._clip_reported: dict = {}  # target -> (count, wall)
        self._comp: Optional[ClippingCompensation] = None

    def attach(self, guard) -> None:
        self.guard = guard
        guard.outgoing.append(self._clip_outgoing)

    def compensation(self, compensate) -> ClippingCompensation:
        """The compensate stage as the forwarding loop is to call it: rewrites clipped."""
        self._comp = ClippingCompensation(compensate, self.envelope, notify=self.clipped)
        return self._comp

    def _clip_outgoing(self, direction: int, msg):
        comp = self._comp
        if comp is None:
            comp = self._comp = ClippingCompensation(None, self.envelope, notify=self.clipped)
        return comp.clip_outgoing(direction, msg)

    # -- the compensation's clips (hot path and the stages' thread) ---------------------
    def clipped(self, target, what, before, after) -> None:
        c = self.ledger.clipped
        c[target] = c.get(target, 0) + 1
        self._clips.append((target, list(what), before, after))

    # -- hooks ------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        self._trust_events(self.gcs.trust, "gcs")
        self._trust_events(self.vehicle.trust, "vehicle")
        led = self.ledger
        while led.first:
            key, raw, detail, wall, target = led.first.popleft()
            self._reported[key] = (1, now)
            self._first_event(key, raw, detail, target)
        for key, n in list(led.keys.items()):
            done, t = self._reported.get(key, (0, now))
            if n > done and now - t >= self.interval:
                self._reported[key] = (n, now)
                reason, peer, kind = key
                self.guard.event(_KIND.get(reason, "link_drop"),
                                 f"mavguard: {n - done} more {kind} dropped ({reason}) from {peer}",
                                 "info", self._vehicle(None), statustext=False, reason=reason, peer=peer,
                                 message=kind, count=n - done, total=n)
        self._foreign_event()
        self._clip_events(now)

    def _vehicle(self, target):
        g = self.guard
        v = g.target(target) if target is not None else None
        if v is None and len(g.vehicles) == 1:
            v = next(iter(g.vehicles.values()))
        return v

    def _first_event(self, key, raw, detail, target) -> None:
        reason, peer, kind = key
        g = self.guard
        what = kind
        if raw is not None:
            try:
                from mavguard.protocol.frames import parse_frame

                what = frame_detail(parse_frame(raw))
            except Exception:  # noqa: BLE001 - a detail is not worth an error
                what = kind
        v = self._vehicle(target)
        if reason in ("untrusted_peer", "untrusted_source"):
            crit = kind.split(" ", 1)[0] in _CRITICAL_NAMES
            who = "untrusted peer" if reason == "untrusted_peer" else "untrusted source at"
            if crit:
                text = f"mavguard: BLOCKED {what} from {who} {peer}"
            else:
                text = f"mavguard: dropping {kind} from {who} {peer}"
            g.event("link_drop", text, "critical" if crit else "warning", v,
                    statustext=crit or self._first_for_peer(reason, peer), reason=reason, peer=peer,
                    message=kind, detail=what, safety_critical=crit)
        elif reason == "envelope":
            g.event("setpoint_rejected", f"mavguard: setpoint dropped: {detail}", "warning", v, statustext=True,
                    reason=reason, peer=peer, field=kind, detail=detail, setpoint=what)
        elif reason == "rate_limit":
            g.event("rate_limited", f"mavguard: rate limit: dropping frames from {peer} "
                    f"({self.gcs.rate:g} B/s, burst {self.gcs.burst:g} B)", "warning", v, statustext=True,
                    reason=reason, peer=peer)
        elif reason == "filter":
            g.event("filtered", f"mavguard: filter {detail} from {peer}", "info", v, statustext=False,
                    reason=reason, peer=peer, key=kind, detail=detail)
        elif reason == "untrusted_vehicle_peer":
            g.event("vehicle_peer_dropped", f"mavguard: BLOCKED datagrams from {peer} on the vehicle link "
                    f"(the vehicle is {peer_name(self.vehicle.trust.addr)})", "critical", v, statustext=True,
                    reason=reason, peer=peer)
        else:
            g.event("link_drop", f"mavguard: dropping {kind} ({reason}) from {peer}", "warning", v,
                    statustext=False, reason=reason, peer=peer, message=kind)

    def _first_for_peer(self, reason: str, peer: str) -> bool:
        k = ("peer", reason, peer)
        if k in self._reported:
            return False
        self._reported[k] = (0, 0.0)
        return True

    def _trust_events(self, trust: PeerTrust, side: str) -> None:
        while trust.changes:
            kind, old, new, wall = trust.changes.popleft()
            if kind == "trusted":
                self.guard.event(f"{side}_trusted", f"mavguard: {side} is {peer_name(new)}", "info",
                                 self._vehicle(None), statustext=False, peer=peer_name(new))
            else:
                self.guard.event(f"{side}_retrusted",
                                 f"mavguard: {side} moved {peer_name(old)} -> {peer_name(new)} "
                                 f"(silent {trust.retrust_after:g} s)", "warning", self._vehicle(None),
                                 statustext=True, peer=peer_name(new), previous=peer_name(old))

    def _foreign_event(self) -> None:
        """A udpout vehicle link drops datagrams from other addresses itself (links.py):
        report its count when it grows."""
        link = self.vehicle_link
        if link is None:
            return
        try:
            n = int(link.counters().get("rx_foreign", 0))
        except Exception:  # noqa: BLE001
            return
        if n > self._foreign:
            first = self._foreign == 0
            self.guard.event("vehicle_peer_dropped",
                             f"mavguard: {n - self._foreign} datagrams from an address other than the "
                             f"vehicle dropped on the vehicle link", "critical" if first else "info",
                             self._vehicle(None), statustext=first, reason="vehicle_foreign",
                             count=n - self._foreign, total=n)
            self._foreign = n

    def _clip_events(self, now: float) -> None:
        while self._clips:
            target, what, before, after = self._clips.popleft()
            done, t = self._clip_reported.get(target, (0, None))
            total = self.ledger.clipped.get(target, 0)
            if t is not None and now - t < self.interval:
                continue
            self._clip_reported[target] = (total, now)
            if what == ["non-finite"]:
                text = "mavguard: correction not finite: not sent, GCS setpoint forwarded"
            else:
                text = f"mavguard: correction clipped to the envelope ({', '.join(what)})"
            fields = {}
            if before is not None:
                fields["before"] = {"p": list(before[1:4]), "v": list(before[4:7]), "a": list(before[7:10])}
            if after is not None:
                fields["after"] = {"p": list(after[1:4]), "v": list(after[4:7]), "a": list(after[7:10])}
            self.guard.event("compensation_clipped", text, "warning", self._vehicle(target),
                             statustext=done == 0, clipped=what, count=total - done, total=total, **fields)

    def document(self) -> dict:
        link = self.ledger.document()
        foreign = 0
        if self.vehicle_link is not None:
            try:
                foreign = int(self.vehicle_link.counters().get("rx_foreign", 0))
            except Exception:  # noqa: BLE001
                foreign = 0
        if foreign:
            link["dropped"].setdefault("vehicle_foreign", {})[peer_name(self.vehicle.trust.addr)] = foreign
            link["dropped_total"] += foreign
        by_msg: dict = {}
        for (reason, peer, kind), n in list(self.ledger.keys.items()):
            by_msg.setdefault(peer, {})[f"{reason}:{kind}"] = n
        return {"gcs": self.gcs.describe(), "vehicle": self.vehicle.describe(), **link, "by_peer": by_msg,
                "envelope": self.envelope.describe(),
                "compensation_clipped": sum(self.ledger.clipped.values())}

    def status(self, doc: dict) -> None:
        doc["link"] = self.document()

    def describe(self, v, doc: dict) -> None:
        led = self.ledger
        n = led.envelope_by_target.get(v.sysid, 0)
        c = led.clipped.get(v.sysid, 0)
        if self.guard is not None and len(self.guard.vehicles) == 1:
            n += led.envelope_by_target.get(0, 0)
            c += led.clipped.get(0, 0)
        doc["envelope"] = {"setpoints_dropped": n, "compensation_clipped": c}


_KIND = {"untrusted_peer": "link_drop", "untrusted_source": "link_drop", "envelope": "setpoint_rejected",
         "rate_limit": "rate_limited", "filter": "filtered", "untrusted_vehicle_peer": "vehicle_peer_dropped",
         "vehicle_sysid": "link_drop"}


def install(cfg, gcs, vehicle, clock: Callable[[], float] = clock_now):
    """The policy from ``cfg`` ([link], [envelope], [filter]) around the two transports:
    (gcs link, vehicle link, stage, info for the ready line).  The stage's
    ``compensation(compensate_stage)`` is what the forwarding loop rewrites with.
    ``ValueError`` (one line) for a configuration that cannot apply to these links."""
    lk = cfg.link
    envelope = SetpointEnvelope(cfg.envelope)
    filters = FilterSet.from_section(cfg.filter)
    ledger = Ledger()
    gcs_pattern = parse_peer(lk.gcs_address, "[link] gcs_address")
    veh_pattern = parse_peer(lk.vehicle_address, "[link] vehicle_address")
    fixed_gcs, fixed_veh = _single_peer(_base(gcs)), _single_peer(_base(vehicle))
    if fixed_gcs is not None and gcs_pattern is not None and not _match(gcs_pattern, fixed_gcs):
        raise ValueError(f"[link] gcs_address {lk.gcs_address!r} is not the --gcs peer {peer_name(fixed_gcs)}")
    if fixed_veh is not None and veh_pattern is not None and not _match(veh_pattern, fixed_veh):
        raise ValueError(f"[link] vehicle_address {lk.vehicle_address!r} is not the --vehicle peer "
                         f"{peer_name(fixed_veh)}")
    gp = GcsPolicy(PeerTrust(gcs_pattern, lk.retrust_after, fixed_gcs), sysid=lk.gcs_sysid,
                   compid=lk.gcs_compid, others=lk.others, filters=filters, envelope=envelope,
                   rate=lk.rate_limit, burst=lk.rate_burst, ledger=ledger, clock=clock)
    vp = VehiclePolicy(PeerTrust(veh_pattern, lk.retrust_after, fixed_veh), sysid=lk.vehicle_sysid,
                       filters=filters, ledger=ledger, clock=clock)
    stage = PolicyStage(gp, vp, vehicle_link=vehicle, envelope=envelope)
    info = {"link": {"others": lk.others, "gcs_address": lk.gcs_address or "first peer",
                     "gcs_sysid": lk.gcs_sysid or None, "gcs_compid": lk.gcs_compid or None,
                     "retrust_after": lk.retrust_after, "vehicle_address": lk.vehicle_address or None,
                     "vehicle_sysid": lk.vehicle_sysid or None, "rate_limit": lk.rate_limit or None,
                     "rate_burst": gp.burst or None, "filters": filters.describe_all() or None},
            "envelope": envelope.describe()}
    return (PolicyLink(gcs, gp, only_trusted=lk.others == "drop"), PolicyLink(vehicle, vp, only_trusted=True),
            stage, info)


def _single_peer(t) -> Optional[Address]:
    """The one peer of a udpout link (links.UdpOut accepts datagrams from it only); None
    for the others (a listening link learns its peers; a tcp or serial link has one
    connection, whose first sender is trusted)."""
    if type(t).__name__ != "UdpOut":
        return None
    try:
        peers = t.peers
    except Exception:  # noqa: BLE001
        return None
    return tuple(peers[0]) if peers else None


def _match(pattern: tuple, addr) -> bool:
    return addr[0] == pattern[0] and (pattern[1] is None or addr[1] == pattern[1])

