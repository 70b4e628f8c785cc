"""What the guard knows about one vehicle (one MAVLink system id).

``VehicleState`` holds, per sysid, what every stage may read and only the guard
writes: the autopilot family and flight mode (HEARTBEAT), the vehicle clock as the
guard sees it (time_boot_ms of the telemetry), the trusted reference (the GCS's last
setpoint to this system, interpreted as the autopilot will interpret it -- see
``autopilot.py`` -- and held between messages), the latest ATTITUDE, the telemetry
rate it actually gets, and counters.  What a stage keeps about a vehicle for itself
(the estimator and its fail-open state, the rate requests, the rewrites) lives in
that stage.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Optional

from mavguard.estimation.model import Reference

from .autopilot import MAV_MODE_FLAG_SAFETY_ARMED, autopilot_name, following_setpoints, mode_name

__all__ = ["VehicleClock", "RateMeter", "AttitudeSample", "VehicleState"]


class VehicleClock:
    """The vehicle's clock as seen from here: time_boot of the latest sample, extrapolated.

    ``speed`` (vehicle seconds per wall second) is measured over the last few wall
    seconds, so a simulator running faster than real time is followed.
    """

    WINDOW = 3.0  # wall seconds

    def __init__(self):
        self.t: Optional[float] = None  # latest time_boot [s]
        self.wall: Optional[float] = None
        self.speed = 1.0
        self._hist: deque = deque()

    def reset(self) -> None:
        self.t = self.wall = None
        self._hist.clear()

    def update(self, t: float, wall: float) -> None:
        if self.t is not None and t <= self.t:
            return
        self.t, self.wall = t, wall
        h = self._hist
        h.append((wall, t))
        window = self.WINDOW
        while len(h) > 2 and wall - h[0][0] > window:
            h.popleft()
        if len(h) >= 2:
            w0, t0 = h[0]
            dw = wall - w0  # h[-1] is (wall, t)
            if dw > 0.2:
                speed = (t - t0) / dw
                self.speed = speed if speed > 1e-3 else 1e-3  # max(1e-3, speed), NaN included

    def now(self, wall: float) -> Optional[float]:
        t = self.t
        if t is None:
            return None
        dw = wall - self.wall
        return t + (dw if dw > 0.0 else 0.0) * self.speed  # max(0.0, dw), NaN included


class RateMeter:
    """Samples per second of vehicle time over the last ``window`` vehicle seconds."""

    def __init__(self, window: float = 2.0):
        self.window = window
        self._t: deque = deque()

    def reset(self) -> None:
        self._t.clear()

    def add(self, t: float) -> None:
        q = self._t
        q.append(t)
        window = self.window
        while q and t - q[0] > window:
            q.popleft()

    def span(self) -> float:
        return self._t[-1] - self._t[0] if len(self._t) >= 2 else 0.0

    def rate(self) -> Optional[float]:
        """None until the window is at least half full."""
        q = self._t
        if len(q) < 3 or q[-1] - q[0] < 0.5 * self.window:
            return None
        return (len(q) - 1) / (q[-1] - q[0])


@dataclass(slots=True)
class AttitudeSample:
    t: float
    angles: tuple  # roll, pitch, yaw
    rates: tuple  # rollspeed, pitchspeed, yawspeed

    def at(self, t: float) -> tuple:
        """(roll, pitch, yaw, p, q, r) extrapolated to ``t`` with the body rates."""
        dt = t - self.t
        r = self.rates
        a = self.angles
        return (a[0] + r[0] * dt, a[1] + r[1] * dt, a[2] + r[2] * dt, r[0], r[1], r[2])


@dataclass
class VehicleState:
    sysid: int
    compid: Optional[int] = None  # the autopilot's component (from HEARTBEAT)
    autopilot: Optional[int] = None
    mav_type: Optional[int] = None
    base_mode: Optional[int] = None
    custom_mode: Optional[int] = None
    # a mode-changing command the vehicle accepted (COMMAND_ACK) since its last HEARTBEAT:
    # it may already fly another mode the 1 Hz HEARTBEAT has not shown yet
    transition: Optional[str] = None
    clock: VehicleClock = field(default_factory=VehicleClock)
    rate: RateMeter = field(default_factory=RateMeter)
    attitude_rate: RateMeter = field(default_factory=RateMeter)
    # trusted reference
    ref: Optional[Reference] = None
    ref_t: Optional[float] = None  # vehicle time (estimated) at which it arrived
    ref_problem: Optional[str] = None  # why the last setpoint could not be used
    sp_signed: bool = False  # the GCS's last setpoint to this vehicle was signed
    attitude: Optional[AttitudeSample] = None
    attitude_prev: Optional[AttitudeSample] = None
    last_sample_t: Optional[float] = None
    # counters
    samples: int = 0
    out_of_order: int = 0
    reboots: int = 0
    setpoints: int = 0
    setpoints_unusable: int = 0
    unverified: int = 0

    @property
    def name(self) -> str:
        return autopilot_name(self.autopilot)

    @property
    def following(self) -> bool:
        return following_setpoints(self.autopilot, self.mav_type, self.base_mode, self.custom_mode)

    @property
    def armed(self) -> Optional[bool]:
        return None if self.base_mode is None else bool(self.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str:
        return mode_name(self.autopilot, self.mav_type, self.custom_mode)

    def summary(self) -> dict:
        """What the guard knows; the stages add theirs (``Guard.summary``)."""
        return {
            "sysid": self.sysid, "compid": self.compid, "autopilot": self.name, "mode": self.mode,
            "armed": self.armed, "telemetry_rate_hz": self.rate.rate(),
            "attitude_rate_hz": self.attitude_rate.rate(), "samples": self.samples,
            "out_of_order": self.out_of_order, "reboots": self.reboots, "setpoints": self.setpoints,
            "setpoints_unusable": self.setpoints_unusable, "unverified_telemetry": self.unverified,
        }
