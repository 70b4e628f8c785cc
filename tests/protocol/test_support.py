"""Checks of the test helpers in support.py: a generator that only ever produced one
message type would make the splitting tests vacuous."""

from __future__ import annotations

import random

from pymavlink.dialects.v20 import ardupilotmega as dialect

from .support import pack, parse_one, random_message


def test_random_messages_cover_the_dialect():
    rng = random.Random(1)
    seen = {random_message(rng).get_msgId() for _ in range(3000)}
    assert len(seen) > 0.9 * len(dialect.mavlink_map)


def test_random_messages_round_trip_through_pymavlink():
    rng = random.Random(2)
    for msgid in sorted(dialect.mavlink_map):
        msg = random_message(rng, dialect.mavlink_map[msgid])
        assert parse_one(pack(msg, seq=3)).get_msgId() == msgid
