"""What the guard knows about one vehicle (one MAVLink system id).

``VehicleState`` holds, per sysid: the autopilot family and flight mode (HEARTBEAT),
the vehicle clock as the guard sees it (time_boot_ms of the telemetry), the trusted
reference (the GCS's last setpoint to this system, interpreted as the autopilot will
interpret it and held between messages), the latest ATTITUDE, the telemetry rate it
actually gets, and its estimator (``mavguard.estimation.engine.Engine``).

The interpretation rules (``interpret_setpoint``) are the autopilots':

* PX4 offboard: a group (position / velocity / acceleration) is used when none of
  its three ignore bits is set; a partly masked group, a force setpoint, a setpoint
  with no group, or a non-finite value is rejected and the vehicle keeps the previous
  setpoint.
* ArduPilot GUIDED: a group counts as absent if any of its bits is set; the accepted
  combinations are pos, pos+vel, pos+vel+acc, vel, vel+acc, acc; anything else makes
  the vehicle stop (hold where it is), which the guard cannot model: the reference
  becomes unknown and the estimator pauses.
* Only MAV_FRAME_LOCAL_NED carries an absolute desired trajectory.  Offset and body
  frames are relative to where the vehicle is when it receives them; the guard does
  not guess that moment, so such a setpoint makes the reference unknown too.

Setpoint-following modes (the estimator runs only in them, since the model is "the
vehicle tracks the setpoint"): PX4 OFFBOARD (custom main mode 6), ArduCopter GUIDED
(4), ArduPlane / Rover GUIDED (15); armed.  A vehicle whose HEARTBEAT was not seen
yet, or whose autopilot is neither, is assumed to follow.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from mavguard.estimation.model import Reference
from mavguard.protocol import SetPositionTargetLocalNed

__all__ = [
    "AUTOPILOT_PX4", "AUTOPILOT_ARDUPILOT", "AUTOPILOT_INVALID", "MAV_TYPE_GCS",
    "autopilot_name", "interpret_setpoint", "following_setpoints", "mode_name",
    "VehicleClock", "RateMeter", "AttitudeSample", "VehicleState",
]

AUTOPILOT_ARDUPILOT = 3
AUTOPILOT_INVALID = 8
AUTOPILOT_PX4 = 12
MAV_TYPE_GCS = 6
MAV_MODE_FLAG_SAFETY_ARMED = 0x80
PX4_MAIN_OFFBOARD = 6
COPTER_TYPES = frozenset((2, 3, 4, 13, 14, 15, 21, 29, 35))  # quad, coax, heli, hexa, octo, tri, dodeca, decarotor...
ARDUCOPTER_GUIDED = 4
ARDU_OTHER_GUIDED = 15  # ArduPlane, Rover
FRAME_LOCAL_NED = 1

_POS, _VEL, _ACC, _FORCE, _YAW = 0x007, 0x038, 0x1C0, 0x200, 0x400

PX4_MAIN_MODES = {1: "manual", 2: "altctl", 3: "posctl", 4: "auto", 5: "acro", 6: "offboard",
                  7: "stabilized", 8: "rattitude", 9: "termination"}
PX4_AUTO_SUBMODES = {1: "ready", 2: "takeoff", 3: "loiter", 4: "mission", 5: "rtl", 6: "land", 8: "follow"}
COPTER_MODES = {0: "stabilize", 1: "acro", 2: "alt_hold", 3: "auto", 4: "guided", 5: "loiter", 6: "rtl",
                7: "circle", 9: "land", 16: "poshold", 17: "brake", 20: "guided_nogps"}


def autopilot_name(autopilot: Optional[int]) -> str:
    return {AUTOPILOT_PX4: "px4", AUTOPILOT_ARDUPILOT: "ardupilot", None: "unknown"}.get(autopilot, "other")


def mode_name(autopilot: Optional[int], mav_type: Optional[int], custom_mode: Optional[int]) -> str:
    if custom_mode is None:
        return "unknown"
    if autopilot == AUTOPILOT_PX4:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = PX4_MAIN_MODES.get(main, f"px4:{custom_mode:#x}")
        return f"{name}.{PX4_AUTO_SUBMODES.get(sub, sub)}" if main == 4 else name
    if autopilot == AUTOPILOT_ARDUPILOT:
        if mav_type in COPTER_TYPES:
            return COPTER_MODES.get(custom_mode, f"mode {custom_mode}")
        return "guided" if custom_mode == ARDU_OTHER_GUIDED else f"mode {custom_mode}"
    return f"mode {custom_mode}"


def following_setpoints(autopilot: Optional[int], mav_type: Optional[int], base_mode: Optional[int],
                        custom_mode: Optional[int]) -> bool:
    """Does a vehicle in this HEARTBEAT state track external position setpoints?"""
    if autopilot is None or base_mode is None:
        return True  # nothing known yet: assume it does (the estimator's warm-up covers the start)
    if not base_mode & MAV_MODE_FLAG_SAFETY_ARMED:
        return False
    if autopilot == AUTOPILOT_PX4:
        return (custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD
    if autopilot == AUTOPILOT_ARDUPILOT:
        if mav_type in COPTER_TYPES:
            return custom_mode == ARDUCOPTER_GUIDED
        return custom_mode == ARDU_OTHER_GUIDED
    return True


def _finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


def interpret_setpoint(sp: SetPositionTargetLocalNed, autopilot: Optional[int]) -> tuple[Optional[Reference], str]:
    """The reference a vehicle of this autopilot family takes from ``sp``.

    Returns (Reference, "ok"), or (None, why) when the vehicle rejects it (PX4: keeps
    the previous setpoint) or does something the guard cannot model (ArduPilot stop,
    relative frames).  See the module docstring for the rules.
    """
    if sp.coordinate_frame != FRAME_LOCAL_NED:
        return None, f"frame {sp.coordinate_frame} is not MAV_FRAME_LOCAL_NED"
    m = sp.type_mask
    if autopilot == AUTOPILOT_ARDUPILOT:
        has_p, has_v, has_a = not m & _POS, not m & _VEL, not m & _ACC
        if has_a and m & _FORCE:
            return None, "force setpoint"
        if (has_p, has_v, has_a) not in ((1, 0, 0), (1, 1, 0), (1, 1, 1), (0, 1, 0), (0, 1, 1), (0, 0, 1)):
            return None, f"type_mask {m:#x}: not a combination GUIDED accepts (the vehicle stops)"
    else:
        groups = [(m & bits) for bits in (_POS, _VEL, _ACC)]
        if any(g not in (0, bits) for g, bits in zip(groups, (_POS, _VEL, _ACC))):
            return None, f"type_mask {m:#x}: a partly masked group (rejected)"
        has_p, has_v, has_a = (g == 0 for g in groups)
        if has_a and m & _FORCE:
            return None, "force setpoint (rejected)"
        if not (has_p or has_v or has_a):
            return None, f"type_mask {m:#x}: no field (rejected)"
    p = v = a = None
    if has_p:
        if not _finite(sp.x, sp.y, sp.z):
            return None, "non-finite position"
        p = np.array((sp.x, sp.y, sp.z), dtype=float)
    if has_v:
        if not _finite(sp.vx, sp.vy, sp.vz):
            return None, "non-finite velocity"
        v = np.array((sp.vx, sp.vy, sp.vz), dtype=float)
    if has_a:
        if not _finite(sp.afx, sp.afy, sp.afz):
            return None, "non-finite acceleration"
        a = np.array((sp.afx, sp.afy, sp.afz), dtype=float)
    yaw = None if m & _YAW or not math.isfinite(sp.yaw) else float(sp.yaw)
    return Reference.trusted(p, v, a, yaw), "ok"  # checked above: finite float 3-arrays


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
        while len(h) > 2 and wall - h[0][0] > self.WINDOW:
            h.popleft()
        if len(h) >= 2:
            dw = h[-1][0] - h[0][0]
            if dw > 0.2:
                self.speed = max(1e-3, (h[-1][1] - h[0][1]) / dw)

    def now(self, wall: float) -> Optional[float]:
        if self.t is None:
            return None
        return self.t + max(0.0, wall - self.wall) * self.speed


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
        while q and t - q[0] > self.window:
            q.popleft()

    def span(self) -> float:
        return self._t[-1] - self._t[0] if len(self._t) >= 2 else 0.0

    def rate(self) -> Optional[float]:
        """None until the window is at least half full."""
        q = self._t
        if len(q) < 3 or q[-1] - q[0] < 0.5 * self.window:
            return None
        return (len(q) - 1) / (q[-1] - q[0])


@dataclass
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
    clock: VehicleClock = field(default_factory=VehicleClock)
    rate: RateMeter = field(default_factory=RateMeter)
    attitude_rate: RateMeter = field(default_factory=RateMeter)
    engine: object = None  # Engine
    engine_mode: str = "monitor"  # what the engine is configured for: monitor | compensate
    # trusted reference
    ref: Optional[Reference] = None
    ref_t: Optional[float] = None  # vehicle time (estimated) at which it arrived
    ref_problem: Optional[str] = None  # why the last setpoint could not be used
    sp_signed: bool = False  # the GCS's last setpoint to this vehicle was signed
    attitude: Optional[AttitudeSample] = None
    attitude_prev: Optional[AttitudeSample] = None
    last_sample_t: Optional[float] = None
    # estimator bookkeeping
    active: bool = False  # the engine is being stepped
    started_t: Optional[float] = None  # vehicle time the engine (re)started: its warm-up runs from here
    pause_reason: Optional[str] = "no telemetry yet"
    out: object = None  # last engine Output
    flag_key: Optional[tuple] = None
    fail_open: Optional[str] = None  # reason, while forwarding unchanged despite compensate mode
    fail_open_since: Optional[float] = None
    healthy_since: Optional[float] = None
    behind_since: Optional[float] = None  # guard clock when a run of late samples began
    disabled_until: float = 0.0  # wall: estimation off after repeated errors
    pending_wall: Optional[float] = None  # wall time of the oldest unprocessed sample (hot loop)
    # rate requests
    requested_at: Optional[float] = None  # wall
    requests: int = 0
    rate_warned_at: float = -1e9
    low_since: Optional[float] = None
    # counters
    samples: int = 0
    steps: int = 0
    skipped: int = 0
    out_of_order: int = 0
    reboots: int = 0
    errors: int = 0
    setpoints: int = 0
    setpoints_unusable: int = 0
    rewritten: int = 0
    rewrite_refused: int = 0
    unverified: int = 0
    step_cost: deque = field(default_factory=lambda: deque(maxlen=2000))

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

    @property
    def compensating(self) -> bool:
        """The hot path may rewrite this vehicle's setpoints now."""
        out = self.out
        return (self.fail_open is None and self.engine_mode == "compensate" and out is not None
                and out.compensating)

    def summary(self) -> dict:
        out = self.out
        cost = sorted(self.step_cost)
        return {
            "sysid": self.sysid, "compid": self.compid, "autopilot": self.name, "mode": self.mode,
            "armed": self.armed, "engine_mode": self.engine_mode,
            "flag": None if out is None else out.flag,
            "compensated": None if out is None else out.compensated,
            "F_hat": None if out is None else [round(float(x), 6) for x in out.F_hat],
            "telemetry_rate_hz": self.rate.rate(), "attitude_rate_hz": self.attitude_rate.rate(),
            "samples": self.samples, "steps": self.steps, "skipped": self.skipped,
            "out_of_order": self.out_of_order, "reboots": self.reboots,
            "restarts": getattr(self.engine, "restarts", 0), "errors": self.errors,
            "setpoints": self.setpoints, "setpoints_unusable": self.setpoints_unusable,
            "rewritten": self.rewritten, "rewrite_refused": self.rewrite_refused,
            "unverified_telemetry": self.unverified, "rate_requests": self.requests,
            "fail_open": self.fail_open, "paused": None if self.active else self.pause_reason,
            "step_cost_us": None if not cost else {
                "mean": round(1e6 * sum(cost) / len(cost), 1),
                "p50": round(1e6 * cost[len(cost) // 2], 1),
                "p99": round(1e6 * cost[min(len(cost) - 1, int(0.99 * len(cost)))], 1)},
        }
