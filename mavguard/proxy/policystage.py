"""The link policy's stage: the ledger's drops and the trust changes as events, the
``"link"`` part of the status document, the envelope's figures per vehicle, and the
compensation's clips."""

from __future__ import annotations

from collections import deque
from typing import Optional

from mavguard.config import EnvelopeSection

from .critical import CRITICAL_NAMES, frame_detail
from .envelope import ClippingCompensation, SetpointEnvelope
from .gates import GcsPolicy, VehiclePolicy
from .peers import PeerTrust, peer_name

__all__ = ["PolicyStage"]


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
            crit = kind.split(" ", 1)[0] in CRITICAL_NAMES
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
