"""The guard's clock: monotonic, in Unix-epoch microseconds, in 4 us steps.

Every time the stages see (an entry's receive time, the deadlines, the stamps of the
frames the guard sends) comes from one reading of this clock, and the recording
stores exactly that reading: MCAP log times are ``us * 1000``, tlog timestamps are
``us`` with MAVProxy's link tag in the two low bits (which is why the steps are 4 us).
A replay turns a stamp back into seconds with ``seconds(us)``, the expression the
live guard used, so it sees bit-identical times and makes bit-identical decisions
(which sample waited for its ATTITUDE, which setpoint was in force at a step).

Monotonic: the epoch offset is fixed when the process starts, so an NTP step while
the daemon runs moves neither the guard's deadlines nor the recorded times.
"""

from __future__ import annotations

import time

__all__ = ["now_us", "now", "seconds", "us_of"]

_OFFSET_NS = time.time_ns() - time.monotonic_ns()
_MASK = ~3


def now_us() -> int:
    """Now, in epoch microseconds (a multiple of 4)."""
    return (time.monotonic_ns() + _OFFSET_NS) // 1000 & _MASK


def seconds(us: int) -> float:
    """A stamp in seconds: the one conversion live and replay share."""
    return us * 1e-6


def now() -> float:
    return now_us() * 1e-6


def us_of(wall: float) -> int:
    """The stamp a time from ``now()`` / ``seconds()`` came from."""
    return round(wall * 1e6)
