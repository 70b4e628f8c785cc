"""A scripted GCS whose clock runs on through a vehicle reboot (``FaultGcs``), its
samples on the flight's time, and the lowest telemetry rate it received."""

from __future__ import annotations

import math
import time
from typing import Callable, Optional

from sitl_mock.testing import REALTIME

from ..gcs import ScriptedGcs, _Clock

__all__ = ["MissionClock", "FaultGcs", "mission_samples", "telemetry_rate_min"]


class MissionClock(_Clock):
    """The scripted GCS's vehicle clock, made continuous across a vehicle reboot: after
    time_boot_ms went back, ``now`` goes on from where it was (the flight's time), and
    ``reboots`` holds (wall, offset) so the samples can be put on that time too."""

    def __init__(self, speed_hint: float):
        super().__init__(speed_hint)
        self.offset = 0.0
        self.reboots: list = []

    def update(self, t: float, wall: float) -> None:
        if self.t is not None and t < self.t - 0.5:  # the vehicle rebooted
            mission = self.now(wall)
            self.offset = mission - t
            self.reboots.append((wall, self.offset))
            self.t, self.wall, self._first = t, wall, (wall, t)
            return
        super().update(t, wall)

    def now(self, wall: float) -> Optional[float]:
        base = super().now(wall)
        return None if base is None else base + self.offset


class FaultGcs(ScriptedGcs):
    """``ScriptedGcs`` with the ``MissionClock``; ``hook(t)`` is called on every turn of
    the flight loop with the flight's time (faults are triggered from it); a true return
    ends the flight."""

    def __init__(self, url: str, **kw):
        super().__init__(url, **kw)
        self.clock = MissionClock(self.clock.speed)

    def fly_with(self, trajectory: Callable, t_end: float, hook: Callable[[float], None],
                 realtime: Optional[int] = REALTIME, **kw):
        """``fly`` with the hook; at ``realtime`` priority where the system allows it, as
        ``mavguard.testing.fly_scenario`` flies (the GCS is part of the world under test)."""
        from .. import sched

        def stop() -> bool:
            t = self.clock.now(time.monotonic())
            return bool(hook(t)) if t is not None else False

        rt = realtime is not None and sched.realtime(realtime) is None
        try:
            return self.fly(trajectory, t_end, stop=stop, **kw)
        finally:
            if rt:
                sched.normal()


def mission_samples(samples: list, clock: MissionClock) -> list:
    """The GCS's samples (t, p, v, wall) on the flight's time (a reboot's offset added)."""
    out = []
    reboots = list(clock.reboots)
    offset, prev = 0.0, None
    for s in samples:
        t = s[0]
        if prev is not None and t < prev - 0.5 and reboots:
            offset = reboots.pop(0)[1]
        prev = t
        out.append((t + offset, *s[1:]))
    return out


def telemetry_rate_min(samples: list, w0: float, w1: float, window: float = 1.0) -> Optional[float]:
    """The lowest LOCAL_POSITION_NED rate the GCS received [Hz] over any ``window`` of wall
    time (sliding by a tenth of it) between wall times ``w0`` and ``w1``."""
    walls = sorted(s[3] for s in samples if w0 <= s[3] <= w1)
    if w1 - w0 < window:
        return None
    import bisect

    lo, k, n = math.inf, 0, int((w1 - w0 - window) / (window / 10)) + 1
    for k in range(n):
        a = w0 + k * window / 10
        c = bisect.bisect_left(walls, a + window) - bisect.bisect_left(walls, a)
        lo = min(lo, c / window)
    return lo
