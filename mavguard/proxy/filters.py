"""Message filters with mavlink-router's keys and semantics.

mavlink-router filters each endpoint at two points (its ``examples/config.sample``
lists the keys; the code is ``src/endpoint.cpp``):

* **In** -- ``Endpoint::allowed_by_incoming_filters``, called by ``Endpoint::handle_read``
  for every message received *from* the endpoint, before it is routed anywhere: a
  message it refuses is dropped as if it had never been received.
* **Out** -- ``Endpoint::accept_msg``, asked for every message about to be written *to*
  the endpoint (after routing).

Each point has three identifiers (MsgId, SrcComp, SrcSys), each an Allow and a Block
list.  An empty list is no filter.  Allow: only the listed values pass; Block: the
listed values are dropped.  The six checks are applied one after another and any one
refusing drops the message, so the lists combine with AND: a message passes when, for
each identifier, it is in the Allow list (if there is one) and not in the Block list.
A value in both lists is therefore dropped (the README: using both on one identifier
"doesn't make sense"; on different identifiers it is how one allows a system and
blocks some of its messages).

The guard is a router with two endpoints, the GCS and the vehicle.  ``[filter]`` is
the vehicle's endpoint, written as in a mavlink-router ``[UdpEndpoint vehicle]``
section:

    ...Out   frames towards the vehicle   (= the GCS endpoint's ...In)
    ...In    frames from the vehicle      (= the GCS endpoint's ...Out)

A configuration written for the GCS's endpoint swaps In and Out.  Both points are
applied where the guard receives the frame (a frame filtered "Out" is not seen by the
estimator either, which must hear only what the vehicle gets), and only to the frames
the guard relays: its own (rate requests, corrections, STATUSTEXT) are governed by its
options.  Differences from mavlink-router: it skips the MsgId checks (and, Out, all
checks) for a message whose id it could not parse (``msg_id == UINT32_MAX``); the guard
parses every frame's header, so every check applies.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

__all__ = ["FilterSet", "FILTER_KEYS"]

#: the twelve keys, mavlink-router's spelling, in its order of evaluation per point
FILTER_KEYS = ("AllowMsgIdOut", "BlockMsgIdOut", "AllowSrcCompOut", "BlockSrcCompOut",
               "AllowSrcSysOut", "BlockSrcSysOut",
               "AllowMsgIdIn", "BlockMsgIdIn", "AllowSrcCompIn", "BlockSrcCompIn",
               "AllowSrcSysIn", "BlockSrcSysIn")


@dataclass(frozen=True)
class _Point:
    allow_msg: frozenset
    block_msg: frozenset
    allow_comp: frozenset
    block_comp: frozenset
    allow_sys: frozenset
    block_sys: frozenset
    names: tuple  # the six keys, for the reason

    @property
    def active(self) -> bool:
        return any((self.allow_msg, self.block_msg, self.allow_comp, self.block_comp, self.allow_sys,
                    self.block_sys))

    def reason(self, msgid: int, sysid: int, compid: int) -> Optional[str]:
        """The key that drops this frame, or None (mavlink-router's order)."""
        n = self.names
        if self.allow_msg and msgid not in self.allow_msg:
            return n[0]
        if self.block_msg and msgid in self.block_msg:
            return n[1]
        if self.allow_comp and compid not in self.allow_comp:
            return n[2]
        if self.block_comp and compid in self.block_comp:
            return n[3]
        if self.allow_sys and sysid not in self.allow_sys:
            return n[4]
        if self.block_sys and sysid in self.block_sys:
            return n[5]
        return None

    def describe(self) -> dict:
        vals = (self.allow_msg, self.block_msg, self.allow_comp, self.block_comp, self.allow_sys, self.block_sys)
        return {k: sorted(v) for k, v in zip(self.names, vals) if v}


class FilterSet:
    """The In and Out points of the vehicle endpoint."""

    def __init__(self, lists: dict):
        def point(suffix):
            keys = tuple(k for k in FILTER_KEYS if k.endswith(suffix))
            return _Point(*(frozenset(lists.get(k) or ()) for k in keys), names=keys)
        self.out = point("Out")
        self.into = point("In")

    @classmethod
    def from_section(cls, section) -> "FilterSet":
        return cls({k: getattr(section, k) for k in FILTER_KEYS})

    @property
    def active(self) -> bool:
        return self.out.active or self.into.active

    def out_reason(self, msgid: int, sysid: int, compid: int) -> Optional[str]:
        """Towards the vehicle: the key that drops the frame, or None."""
        return self.out.reason(msgid, sysid, compid) if self.out.active else None

    def in_reason(self, msgid: int, sysid: int, compid: int) -> Optional[str]:
        """From the vehicle: the key that drops the frame, or None."""
        return self.into.reason(msgid, sysid, compid) if self.into.active else None

    def describe(self, suffix: str) -> dict:
        return (self.out if suffix == "Out" else self.into).describe()

    def describe_all(self) -> dict:
        return {**self.out.describe(), **self.into.describe()}
