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

This module is the entry point (``install``: the policy from the configuration around
the two transports, each wrapped in a ``PolicyLink``); the parts are in their own
modules: ``peers.py`` (``PeerTrust``, the address rules), ``critical.py``
(``SAFETY_CRITICAL``, what a dropped frame asked for), ``gates.py`` (``GcsPolicy``,
``VehiclePolicy``, the ``Ledger``, the rate limit), ``policystage.py`` (``PolicyStage``).
The names of ``__all__`` are importable from here.
"""

from __future__ import annotations

from typing import Callable, Optional

from .clock import now as clock_now
from .critical import SAFETY_CRITICAL
from .envelope import SetpointEnvelope
from .filters import FilterSet
from .gates import OTHERS, GcsPolicy, Ledger, VehiclePolicy
from .peers import Address, PeerTrust, parse_peer, peer_name
from .policystage import PolicyStage

__all__ = ["SAFETY_CRITICAL", "OTHERS", "PeerTrust", "Ledger", "GcsPolicy", "VehiclePolicy", "PolicyLink",
           "PolicyStage", "parse_peer", "peer_name", "install"]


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
