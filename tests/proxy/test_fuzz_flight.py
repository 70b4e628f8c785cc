"""Fuzz into both sides of the guard while the paper's circle is flown through it: a
seeded subset of ``python bench/fuzz.py`` (10^6 datagrams a side) with the same checks.

    scripted GCS -> relay -> guard -> relay -> mock PX4 vehicle

Each relay sends the fuzz (``mavguard.faults.fuzz.fuzz_datagrams``: random bytes,
mutated, truncated and re-headed frames, frames signed with a wrong key, well-formed
frames of foreign systems with NaN / inf / 1e38 values, several frames in one datagram,
64 KB datagrams) from its own socket, the guard's trusted peer on that side, so every
datagram gets past the peer gate into the parser, the envelope, the stages and the
recorders.  The fuzzer paces itself on the receive queues of every socket of the path
(never more than 256 KB waiting), so the kernel drops nothing and a frame that does not
arrive was lost by the guard.

    python -m pytest tests/proxy/test_fuzz_flight.py -q -s      (prints the figures)
"""

from __future__ import annotations

import json

import pytest

from mavguard.testing_faults import check_fuzz, fuzz_flight

pytestmark = pytest.mark.slow

N_PER_SIDE = 20_000
SEED = 1


def test_fuzz_both_sides_during_a_flight(tmp_path):
    res = fuzz_flight(tmp_path, N_PER_SIDE, SEED)
    shown = {k: v for k, v in res.items() if not k.startswith("_") and k != "relays"}
    print("\nfuzz flight: " + json.dumps(shown, default=str))
    check_fuzz(res)
    assert res["recordings"]["tlog_records"] > 2 * N_PER_SIDE  # the fuzz's frames are recorded too
