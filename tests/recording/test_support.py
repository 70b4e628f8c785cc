"""A check of the recording tests' traffic helper (support.py): it must hold what the
recorders are tested on -- MAVLink 1 and 2, signed frames, unknown msgids, many types."""

from __future__ import annotations

import random

from mavguard.protocol import frames

from .support import traffic


def test_traffic_covers_versions_signing_and_many_types():
    items = traffic(random.Random(1), 600)
    kinds = {k for k, _, _ in items}
    assert kinds == {"v1", "v2", "signed", "unknown"}
    assert len({m.get_msgId() for _, m, _ in items if m is not None}) > 100
    for kind, _, raw in items:
        (frame,) = frames(raw)  # each item is exactly one frame for the protocol layer
        assert frame.raw == raw
        assert frame.version == (1 if kind == "v1" else 2)
        assert frame.signed == (kind == "signed")
