"""The two gates every datagram passes before the forwarding loop sees it: the GCS
side's (``GcsPolicy``: the trusted peer and source, the Out filters, the envelope, the
rate limit) and the vehicle side's (``VehiclePolicy``: the vehicle's address and sysid,
the In filters); every drop counted by reason and peer in the ``Ledger``.  The order of
the rules and their reasons: ``policy.py``."""

from __future__ import annotations

from collections import deque
from typing import Callable, Optional

from mavguard.config import LINK_OTHERS as OTHERS
from mavguard.protocol.crc import CRC_EXTRA
from mavguard.protocol.frames import Frame, split

from .clock import now as clock_now
from .critical import SAFETY_CRITICAL, critical_kind, message_name
from .envelope import ENVELOPE_IDS, SetpointEnvelope
from .filters import FilterSet
from .peers import PeerTrust, peer_name

__all__ = ["OTHERS", "MAX_TRACKED", "Ledger", "GcsPolicy", "VehiclePolicy"]

MAX_TRACKED = 256  # distinct (reason, peer, message) keys alerted on; beyond, folded into "*"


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
                    ledger.drop(reason, name, critical_kind(it) if crit else message_name(mid), it.raw, None, now,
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
